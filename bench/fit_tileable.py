"""What ``mgan-fit --tileable`` costs in held-out error, on the bundled example and real captures.

For each capture, through the library (``mgan_training.fit.fit_capture``: views 0-6 fitted,
7-8 held out, the default model, the weight-free feature loss unless ``--vgg``): the plain
fit; its final maps blended afterwards (``mgan_runtime.seams.make_tileable`` alone); and the
fit with ``tileable=True`` (``mgan-fit --tileable``: the latent fit through the generator with
circular padding, then the blend). Each is evaluated at every view: held-out RMSE (gamma
space), the seam score (the largest over the four maps, of the final maps and of the latent's
own) and the frame (the largest difference of an edge row's or column's mean from the
inside's mean, over the channels). Prints JSON with the CPU.

    python bench/fit_tileable.py [--captures examples/metalplates006,yellow_box,bath_tile]
                                 [--iters 500] [--threads 1] [--vgg none] [--model CKPT]
                                 [--tileable-model CKPT]

``--tileable-model`` fits the tileable row with another checkpoint (a fine-tune of the model
with circular padding, ``mgan-train --padding circular``) against the plain fit of ``--model``,
and adds the plain fit of that checkpoint (``plain_tileable_model``: no tile stage, the maps
of a generator trained with circular padding).

A capture named without a folder is looked up in ``../shared/data/captures`` (research use
only: nothing of it is written anywhere).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mgan_runtime.maps import clamp
from mgan_runtime.seams import make_tileable, seam_scores
from mgan_runtime.sysinfo import cpu_info
from mgan_training.fit import FitOptions, fit_capture
from mgan_training.fit.outputs import evaluate

REPO = Path(__file__).resolve().parents[1]
CAPTURES = REPO.parent / "shared" / "data" / "captures"


def capture_path(name: str) -> Path:
    path = Path(name)
    return path if path.exists() else CAPTURES / name


def frame(maps) -> float | None:
    """The largest difference of an edge row's or column's mean from the inside's mean (at
    least 1/8 of the side from the edges), over the nine channels: the zero padding's rim."""
    if maps is None:
        return None
    m = np.asarray(maps, np.float64)
    k = m.shape[-1] // 8
    inside = m[:, k:-k, k:-k].mean(axis=(1, 2))
    edges = [m[:, 0].mean(axis=1), m[:, -1].mean(axis=1), m[:, :, 0].mean(axis=1),
             m[:, :, -1].mean(axis=1)]
    return float(max(np.abs(e - inside).max() for e in edges))


def _fit_row(path: Path, model, options: FitOptions, plain: float | None = None):
    """``(report, row)`` of one timed fit: held-out RMSE (and its ratio to ``plain``), seconds,
    status, seam scores and frames of the final maps and of the latent's."""
    t0 = time.perf_counter()
    rec = fit_capture(path, model, options)
    heldout = rec.metrics["holdout"]["mean_rmse"]
    return rec, {"heldout_rmse": heldout, **({"ratio": heldout / plain} if plain else {}),
                 "seconds": time.perf_counter() - t0, "status": rec.status,
                 "seam": rec.seams["max"], "seam_latent": (rec.seams_latent or {}).get("max"),
                 "frame": frame(rec.maps), "frame_latent": frame(rec.latent_maps)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--captures", default="examples/metalplates006,yellow_box,bath_tile")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--vgg", default="none", help="VGG-19 file, or none (default)")
    p.add_argument("--model", default=None, help="checkpoint (default: the default model)")
    p.add_argument("--tileable-model", default=None,
                   help="checkpoint of the tileable fit (default: --model)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    options = FitOptions(views=range(7), holdout=(7, 8), iterations=args.iters, vgg=args.vgg)
    rows = []
    for name in args.captures.split(","):
        path = capture_path(name)
        if not path.exists():
            rows.append({"capture": name, "error": f"not found: {path}"})
            continue
        rec, plain_row = _fit_row(path, args.model, options)
        plain = plain_row["heldout_rmse"]
        blended = clamp(make_tileable(rec.maps), options.clamps)
        _, metrics = evaluate(blended, rec.capture, rec.fitted, rec.holdout, options.clamps)
        _, tileable_row = _fit_row(path, args.tileable_model or args.model,
                                   dataclasses.replace(options, tileable=True), plain)
        other = None
        if args.tileable_model and args.tileable_model != args.model:
            _, other = _fit_row(path, args.tileable_model, options, plain)
        rows.append({
            "capture": name,
            "plain": plain_row,
            "blend_only": {"heldout_rmse": metrics["holdout"]["mean_rmse"],
                           "ratio": metrics["holdout"]["mean_rmse"] / plain,
                           "seam": seam_scores(blended, render=False)["max"],
                           "change_rmse": float(np.sqrt(np.mean((blended - rec.maps) ** 2)))},
            "tileable": tileable_row,
            **({"plain_tileable_model": other} if other else {}),
        })
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"iters": args.iters, "threads": args.threads, "vgg": args.vgg,
                      "model": args.model, "tileable_model": args.tileable_model or args.model,
                      "cpu": cpu_info(), "captures": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
