"""How well a model embeds materials it never saw: map RMSE after W, W+ and W+N; prints JSON.

    python bench/embed_heldout.py [--model CKPT] [--iters 300] [--picture FILE.jpg]

The materials are the rows of ``models/default/HELDOUT.csv`` whose use says "model card
embedding" (or ``--library source/name,...`` of ``../shared/data/materials``), read with
``load_maps`` at the generator's resolution. Each is embedded with
``mgan_training.fit.embed_maps`` (the paper's Figure 6 experiment, as ``mgan-fit --embed``):
W (one w on every row, noise fixed), then W+ from W's result, then W+ and noise, ``--iters``
iterations each, loss = mean MSE of the four map images. Map RMSE is that of the encoded map
images (albedo, normal (n+1)/2, roughness, specular) against the clamped target.

``--picture`` writes one pair of rows per material: the target (maps, then flash renders), and
its W+N embedding below it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from fit_quality import LIBRARY, heldout_library  # noqa: E402  (bench/ is on sys.path)

from mgan_runtime import maps as svbrdf_maps
from mgan_runtime.errors import MganError
from mgan_runtime.fileio import resize, write_image
from mgan_runtime.mapio import load_maps
from mgan_runtime.sysinfo import cpu_info
from mgan_training import fit as fitting


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", help="checkpoint (default models/default/)")
    p.add_argument("--iters", type=int, default=300, help="iterations per latent space")
    p.add_argument("--library", help="comma-separated source/material (default: HELDOUT.csv)")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--picture", help="write target / W+N embedding rows here (.jpg or .png)")
    p.add_argument("--picture-size", type=int, default=128, help="tile size of the picture")
    p.add_argument("--json", help="also write the JSON here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
    from mgan_training.fit_cli import resolve_model_path
    from mgan_training.train import map_sheet
    try:
        model_path = resolve_model_path(args.model)
        ckpt = load_checkpoint(model_path)
        G = generator_from_checkpoint(ckpt, source=str(model_path)).eval().requires_grad_(False)
        names = [a for a in args.library.split(",") if a] if args.library \
            else heldout_library(use="model card embedding")
        res = G.config.resolution
        targets = [(n, load_maps(LIBRARY / n, res)) for n in names]
    except MganError as e:
        print(f"embed_heldout: error: {e}", file=sys.stderr)
        return 2
    cfg = fitting.EmbedConfig(iterations=args.iters)
    rows, pairs = [], []
    t0 = time.perf_counter()
    for name, gt in targets:
        t = time.perf_counter()
        results = fitting.embed_maps(G, gt, cfg)
        row = {"material": name, "seconds": round(time.perf_counter() - t, 1)}
        for r in results:
            row[r.space] = fitting.map_rmse(r.maps, svbrdf_maps.clamp(gt, cfg.clamps))
        rows.append(row)
        pairs += [svbrdf_maps.clamp(gt, cfg.clamps), results[-1].maps]
        print(json.dumps({"material": name, **{s: round(row[s]["mean"], 4) for s in ("w", "w+", "w+n")}}),
              file=sys.stderr, flush=True)
    spaces = [r.space for r in results] if targets else []
    mean = {s: {k: float(np.mean([row[s][k] for row in rows]))
                for k in ("albedo", "normal", "roughness", "specular", "mean")} for s in spaces}
    out = {"benchmark": "embed_heldout", "cpu": cpu_info(), "model": {"path": str(model_path),
                                                    "kimg": float(ckpt.get("kimg", 0.0)),
                                                    "config": G.config.to_dict()},
           "iterations_per_space": args.iters, "clamps": cfg.clamps.to_dict(),
           "map_rmse": "RMSE of the encoded map images: albedo, normal (n+1)/2, roughness, specular",
           "materials": rows, "mean": mean, "seconds": round(time.perf_counter() - t0, 1),
           "threads": torch.get_num_threads(), "loadavg": [round(x, 2) for x in os.getloadavg()]}
    if args.picture and pairs:
        s = args.picture_size
        small = np.stack([resize(m, (s, s)) for m in pairs])
        write_image(args.picture, map_sheet(small))
        out["picture"] = args.picture
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
