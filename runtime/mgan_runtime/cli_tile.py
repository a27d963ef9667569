"""``mgan-render tile MAPS --out OUT``: make a map set tileable (numpy, no torch).

Reads any map input (:func:`mgan_runtime.mapio.load_maps`, or a latent.npz's stored maps),
applies :func:`mgan_runtime.seams.make_tileable` and writes

- ``OUT/maps/``: the tileable maps (the usual map folder);
- ``OUT/tiled.png``: the material repeated 2x2 before and after, under a distant head-on
  flash and as albedo and normal maps, so the seams (or their absence) show;
- ``OUT/seams.json``: the seam measure before and after (:func:`mgan_runtime.seams.seam_scores`)
  and how much the maps changed (RMSE of the encoded values, everywhere and inside the border
  band of :data:`INSIDE_MARGIN` of the side).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from .cli_common import add_force, is_latent_file
from .errors import MganError
from .figures import labelled_grid
from .fileio import write_image, write_json
from .latent import load_latent
from .mapio import load_maps, maps_to_images, save_maps
from .outputs import check_target, staged_output
from .seams import TILEABLE_SCORE, head_on_render, make_tileable, seam_scores, tiled

INSIDE_MARGIN = 0.125      # the "inside": at least this fraction of the side from every edge
PREVIEW_TILE = 256         # px: side of one repeat in tiled.png (at most)


def add_parser(commands) -> None:
    """Add ``tile`` to mgan-render's sub-parsers action ``commands``."""
    p = commands.add_parser("tile", help="make a map set tileable",
                            description="Make a map set tileable with as little change as "
                            "possible (a gradient-domain blend of all nine channels at once): "
                            "writes OUT/maps/, OUT/tiled.png (2x2 repeats before and after) and "
                            "OUT/seams.json (the seam measure before and after).")
    p.add_argument("maps", help="map input (a maps folder, any common SVBRDF layout, or a "
                   "latent.npz with stored maps)")
    p.add_argument("--resolution", type=int, default=None,
                   help="resize the maps to this square side first (default: as stored)")
    p.add_argument("--bits", type=int, choices=(8, 16), default=16,
                   help="bits per channel of the written map PNGs (default 16)")
    p.add_argument("--out", required=True, help="output folder: missing, empty, or an earlier "
                   "output of mgan-render tile with --force")
    add_force(p)
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log details; -vv for debug")


def _load(path: Path, resolution: int | None) -> np.ndarray:
    if is_latent_file(path):
        lat = load_latent(path)
        if lat.maps is None:
            raise MganError(f"{path}: this latent.npz stores no maps; decode it first "
                            f"(mgan-render {path} --model BUNDLE --out OUT) and tile OUT/maps")
        maps = lat.maps[0] if lat.maps.ndim == 4 else lat.maps
        if resolution is not None and maps.shape[-1] != resolution:
            raise MganError(f"--resolution is not applied to a latent's maps ({maps.shape[-1]} "
                            f"px); tile its decoded maps folder instead")
        return maps
    return load_maps(path, resolution)


def change_rmse(before: np.ndarray, after: np.ndarray, margin: float = INSIDE_MARGIN) -> dict:
    """``{"all", "inside"}``: RMSE of the encoded maps' change over every pixel and over those
    at least ``margin`` of the side away from every edge."""
    d = after.astype(np.float64) - before
    h, w = d.shape[1:]
    mh, mw = int(round(h * margin)), int(round(w * margin))
    inside = d[:, mh:h - mh, mw:w - mw]
    return {"all": float(np.sqrt(np.mean(d ** 2))), "inside": float(np.sqrt(np.mean(inside ** 2))),
            "inside_margin": margin}


def tiled_preview(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The 2x2 repeats of both map sets: rows head-on render, albedo, normal; columns before
    and after. float32 ``[3, H, W]``."""
    side = before.shape[-1]
    step = max(1, int(np.ceil(side / PREVIEW_TILE)))
    rows = []
    images = {"before": maps_to_images(before[:, ::step, ::step]),
              "after": maps_to_images(after[:, ::step, ::step])}
    renders = {k: np.clip(head_on_render(m[:, ::step, ::step]), 0, 1)
               for k, m in (("before", before), ("after", after))}
    rows.append([tiled(renders["before"]), tiled(renders["after"])])
    for name in ("albedo", "normal"):
        rows.append([tiled(images["before"][name]), tiled(images["after"][name])])
    captions = [["before, 2x2", "after, 2x2"], None, None]
    return labelled_grid(rows, ["flash", "albedo", "normal"], captions)


def _score_text(scores: dict) -> str:
    return "none (constant maps)" if scores["max"] is None else f"{scores['max']:.2f}"


def tile_command(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    src = Path(args.maps)
    if args.resolution is not None and args.resolution < 4:
        raise MganError(f"--resolution must be at least 4, found {args.resolution}")
    out = Path(args.out)
    mode = check_target(out, "mgan-render tile", force=args.force, inputs=[src])
    maps = _load(src, args.resolution)
    before = seam_scores(maps)
    after_maps = make_tileable(maps)
    after = seam_scores(after_maps)
    change = change_rmse(maps, after_maps)
    with staged_output(out, "mgan-render tile", mode) as tmp:
        save_maps(tmp / "maps", after_maps, bits=args.bits)
        write_image(tmp / "tiled.png", tiled_preview(maps, after_maps))
        write_json(tmp / "seams.json", {
            "source": str(src), "method": "gradient-domain periodic blend (mgan_runtime.seams)",
            "tileable_score": TILEABLE_SCORE, "before": before, "after": after,
            "change_rmse": change})
    if not args.quiet:
        print(f"mgan-render tile: seam score {_score_text(before)} -> {_score_text(after)} "
              f"(at most {TILEABLE_SCORE} tiles); change RMSE {change['all']:.4f}, inside "
              f"{change['inside']:.4f} -> {out} (maps/, tiled.png, seams.json) "
              f"({time.perf_counter() - t0:.2f} s)")
    return 0
