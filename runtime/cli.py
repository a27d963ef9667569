"""``mgan-render``: re-render materials on machines without torch.

    mgan-render SOURCE --capture DIR --out OUT
    mgan-render SOURCE --views grid3x3 --image-size 6.848 --distance 16 --out OUT [--save-capture]

SOURCE is any map input that :func:`mgan_runtime.mapio.load_maps` reads. With ``--capture`` the
material is rendered at the capture's views and compared with its photos (``compare.png``,
``metrics.json``: per-view RMSE and SSIM in gamma space). With ``--views`` a synthetic flash
layout is rendered instead; ``--save-capture`` makes OUT a capture folder (txt format) with the
ground-truth maps in ``OUT/maps/``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from . import maps as M
from .capture import DEFAULT_LIGHT_POWER, Capture, grid_views, load_capture, orbit_views, \
    save_capture
from .cliutil import run_cli, setup_logging
from .errors import MganError
from .fileio import resize, write_image, write_json
from .mapio import load_maps, save_maps
from .metrics import rmse, ssim
from .render import render_flash

log = logging.getLogger(__name__)

PROG = "mgan-render"
CLAMP_PRESETS = {"paper": M.PAPER_CLAMPS, "new": M.NEW_CODE_CLAMPS, "full": M.FULL_RANGE}


def image_grid(rows: list[list[np.ndarray]], pad: int = 4, fill: float = 1.0) -> np.ndarray:
    """Tile ``[3, H, W]`` images into one ``[3, H', W']`` picture (rows of equal-size tiles)."""
    h, w = rows[0][0].shape[1:]
    ncol = max(len(r) for r in rows)
    out = np.full((3, len(rows) * (h + pad) - pad, ncol * (w + pad) - pad), fill, np.float32)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            if img.shape[1:] != (h, w):
                img = resize(img, (h, w))
            out[:, i * (h + pad):i * (h + pad) + h, j * (w + pad):j * (w + pad) + w] = img
    return out


def view_metrics(photos: np.ndarray, renders: np.ndarray, names: list[str]) -> dict:
    """Per-view RMSE and SSIM in gamma space, and their means."""
    views = [{"view": n, "rmse": rmse(p, r), "ssim": ssim(p, r)}
             for n, p, r in zip(names, photos, renders)]
    return {
        "space": "gamma-encoded [0, 1] (photo / 255 vs clamp(L, 1e-6, 1)^(1/2.2))",
        "views": views,
        "mean_rmse": float(np.mean([v["rmse"] for v in views])),
        "mean_ssim": float(np.mean([v["ssim"] for v in views])),
    }


def _render_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Re-render a material under a capture's views or a synthetic "
        "flash layout. Other modes come as sub-commands in later versions.")
    p.add_argument("source", help="maps: a folder, tex.png strip, 2x2 grid, Deschaintre "
                   "5-tile PNG, PBR folder, or .npy/.npz")
    p.add_argument("--out", required=True, help="output folder")
    g = p.add_argument_group("views (one of --capture or --views)")
    g.add_argument("--capture", help="capture folder or its JSON file: render its views and "
                   "compare with its photos")
    g.add_argument("--views", choices=("grid3x3", "orbit"),
                   help="synthetic collocated flash views instead of a capture")
    g.add_argument("--image-size", type=float, default=6.848,
                   help="material width in cm for --views (default 6.848)")
    g.add_argument("--distance", type=float, default=16.0,
                   help="flash height above the material in cm for --views (default 16)")
    g.add_argument("--spacing", type=float, default=3.0,
                   help="grid spacing / orbit radius in cm for --views (default 3)")
    g.add_argument("--num-views", type=int, default=16, help="views of --views orbit")
    g.add_argument("--light-power", type=float, default=DEFAULT_LIGHT_POWER,
                   help="flash intensity per channel for --views (default 1500)")
    p.add_argument("--resolution", type=int, default=None,
                   help="render resolution (default: the maps' resolution)")
    p.add_argument("--clamps", choices=sorted(CLAMP_PRESETS), default="paper",
                   help="value ranges applied to the maps (paper: roughness [-0.3, 1])")
    p.add_argument("--save-capture", action="store_true",
                   help="write OUT as a capture folder (txt format) with the ground-truth "
                   "maps (16-bit) in OUT/maps")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8,
                   help="bits per channel of the written renders (default 8)")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    return p


def render_command(args: argparse.Namespace) -> int:
    clamps = CLAMP_PRESETS[args.clamps]
    if args.capture and args.views:
        raise MganError("give either --capture or --views, not both")
    if not args.capture and not args.views:
        raise MganError("give --capture DIR (render its views) or --views grid3x3|orbit")
    if args.resolution is not None and args.resolution < 8:
        raise MganError(f"--resolution must be >= 8, found {args.resolution}")
    t0 = time.perf_counter()
    maps = load_maps(args.source, args.resolution)
    res = maps.shape[-1]
    photos = None
    if args.capture:
        cap = load_capture(args.capture, res)
        photos = cap.images
    else:
        if args.views == "grid3x3":
            pos = grid_views(args.distance, args.spacing)
        else:
            if args.num_views < 1:
                raise MganError(f"--num-views must be >= 1, found {args.num_views}")
            pos = orbit_views(args.num_views, args.distance, args.spacing)
        if not (args.image_size > 0):
            raise MganError(f"--image-size must be > 0 cm, found {args.image_size}")
        if not (args.light_power > 0):
            raise MganError(f"--light-power must be > 0, found {args.light_power}")
        cap = Capture(np.zeros((len(pos), 3, 1, 1), np.float32), pos, pos,
                      np.full(3, args.light_power), args.image_size, source="--views")
    renders = render_flash(maps, cap.camera_pos, cap.light_pos, cap.light_power,
                           cap.image_size, clamps=clamps)
    metrics = view_metrics(photos, renders, cap.names) if photos is not None else None

    # everything is computed: only now is anything written
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.save_capture:
        save_capture(out, Capture(renders, cap.camera_pos, cap.light_pos, cap.light_power,
                                  cap.image_size, source=str(out)), bits=args.bits)
        save_maps(out / "maps", maps, bits=16)   # ground truth: 16-bit, not re-quantized
    else:
        for name, img in zip(cap.names, renders):
            write_image(out / f"{name}.png", img, bits=args.bits)
    rows = [list(photos), list(renders)] if photos is not None else \
        [list(renders[i:i + 3]) for i in range(0, len(renders), 3)] if len(renders) == 9 \
        else [list(renders)]
    write_image(out / "compare.png", image_grid(rows))
    if metrics is not None:
        metrics.update({"source": str(args.source), "capture": str(args.capture),
                        "resolution": res, "clamps": clamps.to_dict()})
        write_json(out / "metrics.json", metrics)
    if not args.quiet:
        print(f"{PROG}: {len(renders)} views at {res}x{res} -> {out} "
              f"({time.perf_counter() - t0:.2f} s)")
        if metrics is not None:
            for v in metrics["views"]:
                print(f"  view {v['view']}: RMSE {v['rmse']:.4f}  SSIM {v['ssim']:.4f}")
            print(f"  mean: RMSE {metrics['mean_rmse']:.4f}  SSIM {metrics['mean_ssim']:.4f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mgan-render``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _render_parser()
    args = parser.parse_args(argv)
    setup_logging(quiet=args.quiet)
    return run_cli(PROG, lambda: render_command(args))


if __name__ == "__main__":
    sys.exit(main())
