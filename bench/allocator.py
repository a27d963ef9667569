"""The C allocator's share of a fit iteration: ``bench/fit_speed.py`` with glibc's defaults
against ``--allocator retain`` (what ``mgan-fit`` does), in alternating child processes (the
setting is process-wide and cannot be undone in one process); prints JSON.

    python bench/allocator.py [--configs bf16-cl,fp32-cl] [--rounds 2] [--iters 3] [--warmup 4]
                              [--threads N]

Each round runs both settings back to back, in turn first; the ratio is system / retain of the
median seconds per iteration, per configuration (>1: retaining is faster). Also printed, over the
timed iterations: the minor page faults and the kernel (system) CPU time per iteration, where
the difference comes from, and the peak resident size of each child. The warm-up is 4
iterations: the retained heap grows for the first 3-4 (fragmentation), then stays.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _child(config: str, allocator: str, iters: int, warmup: int, threads: int) -> dict:
    cmd = [sys.executable, os.path.join(HERE, "fit_speed.py"), "--no-floor", "--configs", config,
           "--iters", str(iters), "--warmup", str(warmup), "--allocator", allocator]
    if threads:
        cmd += ["--threads", str(threads)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"allocator: {' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    out = json.loads(done.stdout)
    r = out["results"][0]
    keys = ("seconds_per_iteration", "page_faults_per_iteration", "system_seconds_per_iteration",
            "peak_rss_mb")
    return {**{k: r[k] for k in keys}, "machine": out["machine"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", default="bf16-cl,fp32-cl", help="fit_speed configurations")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--warmup", type=int, default=4)
    p.add_argument("--threads", type=int, default=0)
    args = p.parse_args(argv)
    results, machine = [], None
    for config in [c for c in args.configs.split(",") if c]:
        runs = {"system": [], "retain": []}
        for k in range(args.rounds):
            order = ("system", "retain") if k % 2 == 0 else ("retain", "system")
            for a in order:
                r = _child(config, a, args.iters, args.warmup, args.threads)
                machine = r.pop("machine")
                runs[a].append(r)
                print(json.dumps({"config": config, "allocator": a, **r}), file=sys.stderr,
                      flush=True)
        med = {a: statistics.median(r["seconds_per_iteration"] for r in v) for a, v in runs.items()}
        results.append({
            "config": config,
            "seconds_per_iteration": med,
            "system_over_retain": med["system"] / med["retain"],
            "page_faults_per_iteration": {a: statistics.median(r["page_faults_per_iteration"]
                                                               for r in v) for a, v in runs.items()},
            "system_seconds_per_iteration": {a: statistics.median(
                r["system_seconds_per_iteration"] for r in v) for a, v in runs.items()},
            "peak_rss_mb": {a: max(r["peak_rss_mb"] for r in v) for a, v in runs.items()},
            "runs": runs})
    print(json.dumps({"benchmark": "allocator", "machine": machine, "rounds": args.rounds,
                      "iters": args.iters, "warmup": args.warmup, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
