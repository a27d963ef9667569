"""Held-out error on real flash captures: the default ``mgan-fit`` pipeline against the per-pixel
baseline, run as a user runs them; prints JSON.

    python bench/fit_real.py [--captures yellow_box,bath_tile] [--out DIR] [--threads N]
                             [--iters 2000] [--methods gan,none] [-- EXTRA mgan-fit FLAGS]

For each real capture in ``../shared/data/captures`` (research use only: nothing of them is
written into the repository; the outputs, sheets included, go to ``--out``, default
``out/fit_real``), it runs

    mgan-fit CAPTURE --views 0-6 --holdout 7,8 --out OUT/<method>        (the default pipeline)
    mgan-fit CAPTURE --views 0-6 --holdout 7,8 --prior none --out ...    (the baseline)

with the default model and whatever feature loss the machine has (no VGG weights here: the
documented fallback), and reads each ``report.json``: held-out RMSE (views 7-8, gamma space,
the toolkit's renderer), fitted-view RMSE and wall time. ``ratio`` is the default pipeline's
held-out RMSE over the baseline's (issue target: at most 0.8). Each fit's ``summary.png`` is the
sheet per capture (photos above renders, maps, held-out views framed). The CPU model and ISA are
printed with the results.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CAPTURES = REPO.parent / "shared" / "data" / "captures"
sys.path.insert(0, str(REPO))


def run_fit(capture: Path, method: str, out: Path, args, extra) -> dict:
    cmd = [sys.executable, "-m", "mgan_training.fit_cli", str(capture), "--views", "0-6",
           "--holdout", "7,8", "--out", str(out), "--iters", str(args.iters), "-q"]
    if method == "none":
        cmd += ["--prior", "none"]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if out.exists():
        cmd += ["--force"]          # a fresh fit: never an old report of other settings
    cmd += list(extra)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:], "command": cmd}
    reports = list(out.glob("*/report.json"))
    if len(reports) != 1:
        return {"error": f"expected one report.json under {out}, found {len(reports)}"}
    rep = json.loads(reports[0].read_text())
    m = rep.get("metrics", {})
    return {"heldout_rmse": m.get("holdout", {}).get("mean_rmse"),
            "fitted_rmse": m.get("fitted", {}).get("mean_rmse"),
            "wall_seconds": round(wall, 1), "iterations": rep.get("iterations"),
            "features": (rep.get("features") or {}).get("kind"),
            "stages": [s.get("stage") for s in rep.get("stages", [])],
            "sheet": str(reports[0].parent / "summary.png"),
            "command": " ".join(["mgan-fit"] + cmd[3:])}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--captures", default="yellow_box,bath_tile")
    p.add_argument("--methods", default="gan,none")
    p.add_argument("--out", default=str(REPO / "out" / "fit_real"))
    p.add_argument("--iters", type=int, default=2000)
    p.add_argument("--threads", type=int, default=0, help="mgan-fit --threads (0: auto)")
    args = p.parse_args(argv)
    from mgan_runtime.sysinfo import cpu_info
    rows = []
    for name in args.captures.split(","):
        cap = CAPTURES / name
        if not cap.is_dir():
            print(f"fit_real: {cap} not found, skipped", file=sys.stderr)
            continue
        row = {"capture": name}
        for method in args.methods.split(","):
            row[method] = run_fit(cap, method, Path(args.out) / name / method, args, extra)
            print(json.dumps({"capture": name, method: row[method]}), file=sys.stderr, flush=True)
        g, n = row.get("gan", {}).get("heldout_rmse"), row.get("none", {}).get("heldout_rmse")
        if g is not None and n:
            row["ratio"] = g / n
        rows.append(row)
    print(json.dumps({"benchmark": "fit_real", "cpu": cpu_info(), "threads": args.threads or "auto",
                      "iters": args.iters, "extra_flags": extra, "loadavg": os.getloadavg(),
                      "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
