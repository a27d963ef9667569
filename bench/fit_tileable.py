"""What ``mgan-fit --tileable`` costs in held-out error, on the bundled example and real captures.

For each capture, one fit through the library (``mgan_training.fit.fit_capture``: views 0-6
fitted, 7-8 held out, the default model, the weight-free feature loss unless ``--vgg``), then
its final maps as they are and made tileable (``mgan_runtime.seams.make_tileable``, what
``--tileable`` adds as its last stage), both evaluated at every view: held-out RMSE (gamma
space), the seam score (the largest over the four maps) and the change's RMSE. Prints JSON
with the CPU.

    python bench/fit_tileable.py [--captures examples/metalplates006,yellow_box,bath_tile]
                                 [--iters 500] [--threads 1] [--vgg none]

A capture named without a folder is looked up in ``../shared/data/captures`` (research use
only: nothing of it is written anywhere).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mgan_runtime.seams import make_tileable, seam_scores
from mgan_runtime.sysinfo import cpu_info
from mgan_training.fit import FitOptions, fit_capture
from mgan_training.fit.outputs import evaluate

REPO = Path(__file__).resolve().parents[1]
CAPTURES = REPO.parent / "shared" / "data" / "captures"


def capture_path(name: str) -> Path:
    path = Path(name)
    return path if path.exists() else CAPTURES / name


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--captures", default="examples/metalplates006,yellow_box,bath_tile")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--vgg", default="none", help="VGG-19 file, or none (default)")
    p.add_argument("--model", default=None, help="checkpoint (default: the default model)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    options = FitOptions(views=range(7), holdout=(7, 8), iterations=args.iters, vgg=args.vgg)
    rows = []
    for name in args.captures.split(","):
        path = capture_path(name)
        if not path.exists():
            rows.append({"capture": name, "error": f"not found: {path}"})
            continue
        t0 = time.perf_counter()
        rec = fit_capture(path, args.model, options)
        tiled = make_tileable(rec.maps)
        _, metrics = evaluate(tiled, rec.capture, rec.fitted, rec.holdout, options.clamps)
        plain = rec.metrics["holdout"]["mean_rmse"]
        tile = metrics["holdout"]["mean_rmse"]
        rows.append({
            "capture": name, "status": rec.status, "seconds": time.perf_counter() - t0,
            "heldout_rmse": plain, "heldout_rmse_tileable": tile, "ratio": tile / plain,
            "seam": seam_scores(rec.maps, render=False)["max"],
            "seam_tileable": seam_scores(tiled, render=False)["max"],
            "seam_latent": (rec.seams_latent or {}).get("max"),
            "change_rmse": float(np.sqrt(np.mean((tiled - rec.maps) ** 2))),
        })
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"iters": args.iters, "threads": args.threads, "vgg": args.vgg,
                      "cpu": cpu_info(), "captures": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
