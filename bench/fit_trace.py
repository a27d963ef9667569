"""Where the latent fit's error on views it does not see turns: the held-out RMSE along the
iterations of a latent fit of real captures; prints JSON.

    python bench/fit_trace.py [--captures quick|all|NAME,...] [--views 0-5] [--validation 6]
                              [--holdout 7,8] [--iters 2000] [--every 100] [--model PATH]
                              [--out FILE] [-- EXTRA FitOptions as NAME=VALUE]

Fits the latent of each shared real capture (``bench/fit_real.py``'s captures) on ``--views``
with fixed options (the weight-free loss, fp32 on the CPU, one thread, no refinement: the
latent fit alone, not comparable with ``bench/fit_real.py``'s pipeline rows), and every ``--every``
iterations decodes the current latent (not the best so far) and renders it at every view:
the RMSE of the fitted views, of the ``--validation`` view (a view the fit does not see but a
user has: the photo an early stop could watch) and of the ``--holdout`` views (gamma space, the
toolkit's numpy renderer, as ``mgan-fit``'s report). The trace says whether fewer iterations
would generalize better and whether the validation view tells when. Research use only: nothing
of the captures is written. The CPU model and ISA are printed with the results.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


FIXED = ("views", "holdout", "iterations", "refine", "vgg", "precision", "device")


def parse_extra(words: list[str]) -> dict:
    """``NAME=VALUE`` pairs of FitOptions fields: ints, floats, else the text; the fields that
    this script sets itself (:data:`FIXED`) are refused."""
    out = {}
    for w in words:
        name, eq, value = w.partition("=")
        if not eq or not name:
            raise SystemExit(f"fit_trace.py: expected NAME=VALUE after --, found {w!r}")
        if name in FIXED:
            raise SystemExit(f"fit_trace.py: {name} is set by the script's own options")
        for kind in (int, float, str):
            try:
                out[name] = kind(value)
                break
            except ValueError:
                continue
    return out


def trace_capture(path: Path, G, args, extra: dict) -> dict:
    import torch

    from mgan_runtime.capture import load_capture
    from mgan_runtime.preview import view_metrics
    from mgan_training.fit import FitOptions, fit_capture
    from mgan_training.fit.engine import decode_latent
    from mgan_training.fit.inputs import select_views
    from mgan_training.fit.latent_fit import latent_from_numpy
    from mgan_training.fit.outputs import evaluate
    cap = load_capture(path, G.config.resolution)
    n = len(cap.names)
    fit, hold = select_views(n, args.views, args.holdout, path.name)
    val, _ = select_views(n, args.validation, None, path.name, ("--validation", "--holdout")) \
        if args.validation else ([], [])
    fit = [i for i in fit if i not in val]
    opts = FitOptions(views=tuple(fit), holdout=tuple(hold), iterations=args.iters, refine=0,
                      vgg="none", precision="fp32", device="cpu", **extra)
    rows = []
    t0 = time.process_time()

    def callback(stage, it, info):
        if stage != "latent" or (it + 1) % args.every or "snapshot" not in info:
            return None
        st = info["snapshot"]()
        if len(st.rows) != 1:                       # the two starts' warm-up
            return None
        lat = latent_from_numpy(st.w_plus[0:1], [x[0:1] for x in st.noise])
        with torch.no_grad():
            maps = decode_latent(G, lat, opts.clamps)
        renders, m = evaluate(maps, cap, fit, hold, opts.clamps)
        row = {"iteration": it + 1, "fitted": round(m["fitted"]["mean_rmse"], 5),
               "holdout": round(m["holdout"]["mean_rmse"], 5)}
        if val:
            row["validation"] = round(view_metrics(cap.images[val], renders[val],
                                                   [cap.names[i] for i in val])["mean_rmse"], 5)
        rows.append(row)
        print(json.dumps({"capture": path.name, **row}), file=sys.stderr, flush=True)
        return None

    rep = fit_capture(cap, args.model, opts, callback=callback)   # its stored starts, as mgan-fit
    best_hold = min(rows, key=lambda r: r["holdout"]) if rows else None
    best_val = min(rows, key=lambda r: r["validation"]) if rows and val else None
    return {"capture": path.name, "views": fit, "validation": val, "holdout": hold,
            "options": extra, "trace": rows, "best_latent_holdout": rep.metrics["holdout"]["mean_rmse"],
            "lowest_holdout_at": best_hold, "lowest_validation_at": best_val,
            "cpu_s": round(time.process_time() - t0, 1)}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra_words = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--captures", default="quick")
    ap.add_argument("--views", default="0-5")
    ap.add_argument("--validation", default="6")
    ap.add_argument("--holdout", default="7,8")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--model", default=None)
    ap.add_argument("--out", default=None, help="also write the JSON lines here (appended)")
    args = ap.parse_args(argv)
    import fit_real
    import torch

    from mgan_runtime.sysinfo import cpu_info
    from mgan_training.fit.pipeline import load_fit_model
    torch.set_num_threads(1)
    found = fit_real.find_captures()
    names = (fit_real.QUICK if args.captures == "quick" else sorted(found)
             if args.captures == "all" else args.captures.split(","))
    missing = [c for c in names if c not in found]
    if missing:
        print(f"fit_trace: no such capture under {fit_real.SHARED_CAPTURES}: {', '.join(missing)}",
              file=sys.stderr)
        return 2
    G = load_fit_model(args.model)[0]
    extra = parse_extra(extra_words)
    print(json.dumps({"cpu": cpu_info(), "date": time.strftime("%Y-%m-%d")}), flush=True)
    for name in names:
        res = trace_capture(found[name], G, args, extra)
        line = json.dumps(res)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
