"""How well the seam measure separates tileable maps from crops, and what the tile blend does.

For each CC0 material of an index (the shared set of 70, or the vendored ones): the maps as
published (tileable), rolled by half their size (still tileable, the border now inside: the
new wrap is one of their interior lines), and four crops of 78 % of the side at off-grid
corners (not tileable). Each gets its seam score (the largest over the four maps,
``mgan_runtime.seams.seam_scores``); each crop is then blended (``make_tileable``) and scored
again, with the RMSE of the change inside (at least 1/8 of the side from the edges). Prints
JSON with the CPU (the figures do not depend on it).

    python bench/seams.py [--index ../shared/data/materials] [--resolution 256]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from mgan_runtime.cli_tile import change_rmse
from mgan_runtime.mapio import load_maps
from mgan_runtime.seams import SEAM_QUANTILE, SEAM_SCALES, make_tileable, seam_scores
from mgan_runtime.sysinfo import cpu_info

REPO = Path(__file__).resolve().parents[1]
CROP = 0.78
CORNERS = ((0.07, 0.11), (0.13, 0.05), (0.20, 0.17), (0.03, 0.19))


def crops(maps: np.ndarray) -> list[np.ndarray]:
    """Four crops of ``CROP`` of the side at the off-grid ``CORNERS``."""
    n0 = maps.shape[-1]
    n = int(CROP * n0)
    return [maps[:, int(y * n0):int(y * n0) + n, int(x * n0):int(x * n0) + n]
            for y, x in CORNERS]


def score(maps: np.ndarray) -> float | None:
    return seam_scores(maps, render=False)["max"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--index", default=str(REPO.parent / "shared" / "data" / "materials"),
                   help="folder with index.csv (default: the shared CC0 set)")
    p.add_argument("--resolution", type=int, default=256,
                   help="load the maps at this side (area shrink keeps them tileable; 0: as "
                   "stored)")
    args = p.parse_args(argv)
    root = Path(args.index)
    if not (root / "index.csv").is_file():
        print(f"bench/seams.py: no index.csv in {root}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = []
    with open(root / "index.csv", newline="") as f:
        for r in csv.DictReader(f):
            maps = load_maps(root / r["source"] / r["material"], args.resolution or None)
            h, w = maps.shape[1:]
            cut = crops(maps)
            tiled = [make_tileable(c) for c in cut]
            rows.append({
                "material": r["material"], "kind": r.get("kind") or "",
                "published": score(maps),
                "rolled": score(np.roll(maps, (h // 2, w // 2), axis=(1, 2))),
                "crops": [score(c) for c in cut],
                "crops_tiled": [score(t) for t in tiled],
                "change_inside_rmse": [change_rmse(c, t)["inside"] for c, t in zip(cut, tiled)],
            })
    print(json.dumps({"index": str(root), "resolution": args.resolution,
                      "quantile": SEAM_QUANTILE, "scales": list(SEAM_SCALES), "crop": CROP,
                      "corners": CORNERS, "seconds": time.perf_counter() - t0,
                      "cpu": cpu_info(), "materials": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
