"""``mgan-render``: materials on machines without torch (onnxruntime + the numpy renderer).

    mgan-render SOURCE --capture DIR --out OUT                  re-render at a capture's views
    mgan-render SOURCE --views grid3x3 [--save-capture] --out OUT    synthetic flash views
    mgan-render LATENT.npz --model BUNDLE --out OUT [--views orbit] [--video relight.mp4] [--gltf]
    mgan-render SOURCE [--capture DIR | --views grid3x3] --html OUT     the viewer OUT/index.html
    mgan-render sample --model BUNDLE --seeds 0-7 [--truncation 0.7] --out OUT
    mgan-render morph A.npz B.npz --model BUNDLE --steps 9 --out OUT
    mgan-render vary LATENT.npz --model BUNDLE --seeds 0-7 --keep coarse|fine --out OUT
    mgan-render refine LATENT.npz --capture DIR --out OUT
    mgan-render render sample --views grid3x3 --out OUT     a SOURCE named like a sub-command

SOURCE is any map input that :func:`mgan_runtime.mapio.load_maps` reads, or a latent.npz
(decoded with ``--model``, or its stored maps when no model is given). Renders at capture
views go to ``OUT/NN.png`` with ``compare.png`` (photos above renders) and ``metrics.json``
(per-view RMSE and SSIM in gamma space) when there are photos.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import maps as M
from .capture import (
    DEFAULT_LIGHT_POWER,
    PREVIEW_IMAGE_SIZE,
    Capture,
    grid_views,
    load_capture,
    orbit_views,
    save_capture,
)

# the names marked noqa: F401 lived here before: they stay importable from here
from .cli_common import (  # noqa: F401
    add_force,
    is_latent_file,
    latent_maps,
    load_model,
    single_material,
    video_target,
    write_video_file,
)
from .cliutil import run_cli, setup_logging, split_command
from .errors import MganError
from .fileio import resize, write_image, write_json
from .latent import Latent, clamps_extra, latent_clamps, load_latent  # noqa: F401
from .mapio import load_maps, save_maps
from .outputs import check_new_file, check_target, is_within, staged_output
from .preview import (  # noqa: F401
    PREVIEW_VIEW,
    image_grid,
    material_row,
    relight_positions,
    view_metrics,
)
from .render import render_flash

log = logging.getLogger(__name__)

PROG = "mgan-render"
CLAMP_PRESETS = M.CLAMP_PRESETS           # re-exported (the --clamps names)
SUBCOMMANDS = ("sample", "morph", "vary", "refine")


# --------------------------------------------------------------------------------------------
# mgan-render SOURCE


def _render_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Render a material (maps or latent.npz) at a capture's views or "
        "at synthetic flash views. Sub-commands: " + ", ".join(SUBCOMMANDS) +
        " (mgan-render SUB --help).",
        epilog="A SOURCE named like a sub-command (a maps folder called 'sample'): name the "
        "default command, 'mgan-render render sample ...', or write the path as './sample'.")
    p.add_argument("source", help="maps (folder, tex.png strip, 2x2 grid, Deschaintre 5-tile "
                   "PNG, PBR folder, .npy/.npz) or a latent.npz")
    p.add_argument("--out", help="output folder: missing, empty, or an earlier mgan-render "
                   "output with --force (built beside it, renamed when complete); required "
                   "unless --html is given")
    add_force(p)
    p.add_argument("--html", metavar="OUT",
                   help="write the viewer OUT/index.html (OUT ending in .html: that file): "
                   "one self-contained page with live relighting (WebGL2), the maps, and the "
                   "views with their photos, renders and metrics; alone, or beside --out")
    p.add_argument("--model", help="model bundle to decode a latent (default: MGAN_MODEL)")
    g = p.add_argument_group("views")
    g.add_argument("--capture", help="capture folder or its JSON file: render its views and "
                   "compare with its photos")
    g.add_argument("--views", choices=("grid3x3", "orbit"),
                   help="synthetic collocated flash views (novel views when a capture or a "
                   "latent's geometry gives the main views)")
    g.add_argument("--image-size", type=float, default=None,
                   help="material width in cm for --views (default: the capture's, else "
                        f"{PREVIEW_IMAGE_SIZE})")
    g.add_argument("--distance", type=float, default=16.0,
                   help="flash height above the material in cm for --views (default 16)")
    g.add_argument("--spacing", type=float, default=3.0,
                   help="grid spacing / orbit radius in cm for --views (default 3)")
    g.add_argument("--num-views", type=int, default=16, help="views of --views orbit")
    g.add_argument("--light-power", type=float, default=None,
                   help="flash intensity per channel for --views (default: the capture's, "
                   "else 1500)")
    p.add_argument("--resolution", type=int, default=None,
                   help="render resolution (default: the maps' resolution)")
    p.add_argument("--clamps", choices=sorted(CLAMP_PRESETS), default=None,
                   help="value ranges applied to the maps (default: a latent's own, else the "
                   "model's; maps are rendered as they are, within [-1, 1])")
    p.add_argument("--save-capture", action="store_true",
                   help="write the rendered main views (--views, or a latent's fitted views) "
                   "as a capture folder (txt format) with the ground-truth maps (16-bit, "
                   "clamped) in OUT/maps; OUT must not hold another capture")
    p.add_argument("--video", metavar="FILE.mp4",
                   help="relighting video: the flash moves over the sample (a name inside OUT, "
                   "or an absolute path to a new file elsewhere)")
    p.add_argument("--frames", type=int, default=72, help="frames of --video (default 72)")
    p.add_argument("--gltf", action="store_true",
                   help="also write a glTF 2.0 quad with the maps to OUT/gltf/")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8,
                   help="bits per channel of the written renders (default 8)")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log details (providers, choices); -vv for debug")
    return p


def render_command(args: argparse.Namespace) -> int:
    if args.resolution is not None and args.resolution < 8:
        raise MganError(f"--resolution must be >= 8, found {args.resolution}")
    for name in ("distance", "spacing"):
        if not getattr(args, name) > 0:
            raise MganError(f"--{name} must be > 0 cm, found {getattr(args, name)}")
    if args.image_size is not None and not args.image_size > 0:
        raise MganError(f"--image-size must be > 0 cm, found {args.image_size}")
    if args.light_power is not None and not args.light_power > 0:
        raise MganError(f"--light-power must be > 0, found {args.light_power}")
    if args.num_views < 1 or args.frames < 2:
        raise MganError("--num-views must be >= 1 and --frames >= 2")
    if not args.out:
        if not args.html:
            raise MganError("give --out OUT (renders, maps) and/or --html OUT (the viewer page)")
        used = [f for f, v in (("--video", args.video), ("--gltf", args.gltf),
                               ("--save-capture", args.save_capture)) if v]
        if used:
            raise MganError(f"{', '.join(used)} need{'s' if len(used) == 1 else ''} --out OUT "
                            f"(the files go there)")
    t0 = time.perf_counter()
    source = Path(args.source)
    latent = None
    model = None
    if args.capture and args.out and \
            Path(args.capture).resolve() == Path(args.out).resolve():
        raise MganError("--out must not be the --capture folder (its photos would be "
                        "overwritten)")
    out, mode, video_rel, video_abs = None, None, None, None
    inputs = [source, args.capture, args.model or os.environ.get("MGAN_MODEL")]
    if args.out:
        out = Path(args.out)
        mode = check_target(out, PROG, force=args.force, inputs=inputs)
        video_rel, video_abs = video_target(out, args.video) if args.video else (None, None)
    # the viewer page: inside OUT (staged with it), a new .html file, or a folder of its own
    # under the same rule as OUT; all checked before any work
    html = _html_target(Path(args.html), out, args.force, inputs) if args.html else None
    if is_latent_file(source):
        latent = load_latent(source)
        single_material(latent, str(source))
        model = load_model(args.model, required=latent.maps is None)
        maps = latent_maps(latent, model, str(source))[0]
        if args.resolution and maps.shape[-1] != args.resolution:
            maps = np.clip(resize(maps, (args.resolution, args.resolution)), -1, 1)
    else:
        if args.model:
            log.info("--model is not used: %s is a set of maps", source)
        maps = load_maps(source, args.resolution)
    clamps = CLAMP_PRESETS[args.clamps] if args.clamps else \
        (latent_clamps(latent, model) if latent is not None else M.FULL_RANGE)
    res = maps.shape[-1]

    # the main views: a capture, else the latent's geometry, else synthetic views
    cap, photos = None, None
    if args.capture:
        cap = load_capture(args.capture, res)
        photos = cap.images
    elif latent is not None and latent.has_geometry():
        pos = np.asarray(latent.camera_pos, np.float64)
        light = np.asarray(latent.light_pos if latent.light_pos is not None else pos)
        cap = Capture(np.zeros((len(pos), 3, 1, 1), np.float32), pos, light,
                      latent.light_power if latent.light_power is not None
                      else np.full(3, DEFAULT_LIGHT_POWER), latent.image_size,
                      source=f"{source} (fitted views)")
    size = args.image_size or (cap.image_size if cap is not None else PREVIEW_IMAGE_SIZE)
    power = np.full(3, args.light_power) if args.light_power else \
        (cap.light_power if cap is not None else np.full(3, DEFAULT_LIGHT_POWER))
    synthetic = None
    if args.views:
        pos = grid_views(args.distance, args.spacing) if args.views == "grid3x3" else \
            orbit_views(args.num_views, args.distance, args.spacing)
        synthetic = Capture(np.zeros((len(pos), 3, 1, 1), np.float32), pos, pos, power, size,
                            source="--views")
    if cap is None and synthetic is None and not args.out:   # --html alone, no views
        return _html_only(args, html, maps, clamps, size, power, [], latent, model, t0)
    if cap is None and synthetic is None:
        raise MganError("give --capture DIR (render its views) or --views grid3x3|orbit"
                        + (" (this latent stores no capture geometry)" if latent else ""))
    if cap is None:
        cap, synthetic = synthetic, None
    if args.save_capture and photos is not None:
        raise MganError("--save-capture writes synthetic renders as a capture: use it with "
                        "--views, not --capture")
    if args.save_capture:
        from .capture import check_capture_target
        check_capture_target(args.out, cap.num_views)   # refuse before any work is written

    renders = render_flash(maps, cap.camera_pos, cap.light_pos, cap.light_power,
                           cap.image_size, clamps=clamps)
    metrics = view_metrics(photos, renders, cap.names) if photos is not None else None
    novel = render_flash(maps, synthetic.camera_pos, synthetic.light_pos,
                         synthetic.light_power, synthetic.image_size, clamps=clamps) \
        if synthetic is not None else None
    frames = None
    if args.video:
        dist = float(np.mean(cap.camera_pos[:, 2])) if photos is not None or latent else \
            args.distance
        vpos = relight_positions(args.frames, dist, 0.5 * cap.image_size)

        def frames():   # rendered 12 at a time while the video is written
            for i in range(0, len(vpos), 12):
                yield from render_flash(maps, vpos[i:i + 12], vpos[i:i + 12], power,
                                        cap.image_size, clamps=clamps)

    html_views = None
    if args.html:
        html_views = _html_views(cap, renders, photos, metrics, synthetic, novel)
        if not args.out:
            return _html_only(args, html, maps, clamps, cap.image_size, cap.light_power,
                              html_views, latent, model, t0, metrics)
    html_in_out = html is not None and html[0] == "in_out"

    # everything is checked: only now is anything written, into a sibling renamed at the end
    with staged_output(out, PROG, mode) as tmp:
        written = _write_render(tmp, args, maps, clamps, cap, photos, renders, metrics, novel,
                                latent, res)
        if frames is not None:
            got = write_video_file(tmp / video_rel if video_rel else video_abs, frames)
            written.append(str(out / got.relative_to(tmp)) if video_rel else str(got))
        if html_in_out:          # the page is part of OUT: staged with it
            got = _write_html(args, maps, clamps, cap.image_size, cap.light_power, html_views,
                              latent, model, metrics, target=tmp / html[1])
            written.append(str(out / got.relative_to(tmp)))
    if html is not None and not html_in_out:
        written.append(str(_emit_html(html, args, maps, clamps, cap.image_size,
                                      cap.light_power, html_views, latent, model, metrics)))
    if not args.quiet:
        extra = f"; also {', '.join(written)}" if written else ""
        print(f"{PROG}: {len(renders)} views at {res}x{res} -> {out} "
              f"({time.perf_counter() - t0:.2f} s){extra}")
        if metrics is not None:
            for v in metrics["views"]:
                print(f"  view {v['view']}: RMSE {v['rmse']:.4f}  SSIM {v['ssim']:.4f}")
            print(f"  mean: RMSE {metrics['mean_rmse']:.4f}  SSIM {metrics['mean_ssim']:.4f}")
    return 0


def _write_render(out: Path, args, maps, clamps, cap, photos, renders, metrics, novel, latent,
                  res) -> list[str]:
    written = []
    if args.save_capture:
        save_capture(out, Capture(renders, cap.camera_pos, cap.light_pos, cap.light_power,
                                  cap.image_size, source=str(out)), bits=args.bits)
        # ground truth: what was rendered (clamped), 16-bit, not re-quantized to 8 bits
        save_maps(out / "maps", M.clamp(maps, clamps), bits=16, clamps=clamps)
    else:
        for name, img in zip(cap.names, renders):
            write_image(out / f"{name}.png", img, bits=args.bits)
        if latent is not None:
            save_maps(out / "maps", maps, clamps=clamps)
            save_maps(out / "maps16", maps, bits=16, clamps=clamps)
            written.append("maps/, maps16/")
    rows = [list(photos), list(renders)] if photos is not None else \
        [list(renders[i:i + 3]) for i in range(0, len(renders), 3)] if len(renders) == 9 \
        else [list(renders)]
    write_image(out / "compare.png", image_grid(rows))
    if metrics is not None:
        metrics.update({"source": str(args.source), "capture": str(args.capture),
                        "resolution": res, "clamps": clamps.to_dict()})
        write_json(out / "metrics.json", metrics)
    if novel is not None:
        for i, img in enumerate(novel):
            write_image(out / "novel" / f"{i:02d}.png", img, bits=args.bits)
        write_image(out / "novel.png", image_grid([list(novel[i:i + 4])
                                                   for i in range(0, len(novel), 4)]))
        written.append("novel/")
    if args.gltf:
        from .gltf import write_gltf
        got = write_gltf(out / "gltf", maps, cap.image_size, clamps=clamps)
        written.append(got.relative_to(out).as_posix())
    return written


def _html_views(cap, renders, photos, metrics, synthetic, novel) -> list:
    """The views of the viewer page: the main views (with photos and metrics when there are
    photos), then the novel views of ``--views``."""
    from .viewer import ViewerView
    views = []
    for i, name in enumerate(cap.names):
        m = metrics["views"][i] if metrics is not None else {}
        views.append(ViewerView(name, cap.camera_pos[i], cap.light_pos[i],
                                photos[i] if photos is not None else None, renders[i],
                                "view", m.get("rmse"), m.get("ssim")))
    if synthetic is not None:
        for i in range(synthetic.num_views):
            views.append(ViewerView(f"novel {i:02d}", synthetic.camera_pos[i],
                                    synthetic.light_pos[i], None, novel[i], "view"))
    return views


def _write_html(args, maps, clamps, image_size, power, views, latent, model, metrics=None,
                target=None):
    from .viewer import write_viewer
    info = {"source": {"source": str(args.source), "capture": args.capture,
                       "kind": "latent" if latent is not None else "maps",
                       "clamps": clamps.to_dict()}}
    if model is not None:
        info["model"] = {"name": model.name, "sha256": model.model_sha256,
                         "resolution": model.resolution, "bundle": str(model.bundle),
                         "providers": model.providers}
    elif latent is not None:
        info["model"] = {"name": latent.model, "sha256": latent.model_sha256,
                         "note": "decoded from the maps stored in the latent"}
    info["settings"] = {k: v for k, v in vars(args).items() if v is not None and k != "source"}
    if metrics is not None:
        info["metrics"] = {"mean_rmse": metrics["mean_rmse"], "mean_ssim": metrics["mean_ssim"],
                           "space": metrics["space"]}
    src = Path(args.source).resolve()
    title = src.stem if src.is_file() else src.name
    if title in ("maps", "maps16", "16bit", "maps_latent", "latent") and src.parent.name:
        title = f"{src.parent.name}/{title}"          # out/<capture>/maps: name the capture
    return write_viewer(target if target is not None else args.html, maps, image_size=image_size,
                        light_power=power,
                        views=views, clamps=clamps, title=title, source=str(args.source),
                        info=info)


def _html_target(path: Path, out: Path | None, force: bool, inputs) -> tuple:
    """Where ``--html`` goes, checked: ``("in_out", relative path inside OUT)``, ``("file",
    path)`` for a new ``.html`` file (with ``--force`` an earlier viewer page may be replaced)
    or ``("dir", folder, mode)`` for a folder under the rule of :func:`check_target`."""
    if out is not None and is_within(path, out):
        rel = path.resolve().relative_to(out.resolve())
        if rel == Path("."):
            rel = Path("index.html")
        elif rel.suffix.lower() not in (".html", ".htm"):
            rel = rel / "index.html"
        return ("in_out", rel)
    if path.suffix.lower() in (".html", ".htm"):
        for p in inputs:
            if p and is_within(path, Path(p)):
                raise MganError(f"--html {path}: lies inside the input {p}")
        if path.is_file() and _is_viewer_page(path):         # an earlier page: --force
            if not force:
                raise MganError(f"--html {path}: exists (an earlier viewer page): pass "
                                f"--force to replace it or choose another name")
            return ("file", path)
        return ("file", check_new_file(path, "--html"))
    return ("dir", path, check_target(path, PROG, force=force, inputs=inputs, what="--html"))


def _is_viewer_page(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return b'<meta name="generator" content="mgan_runtime.viewer">' in f.read(4096)
    except OSError:
        return False


def _emit_html(html: tuple, args, maps, clamps, image_size, power, views, latent, model,
               metrics=None) -> Path:
    """Write the page to a target of :func:`_html_target` (not one inside OUT)."""
    if html[0] == "file":
        return _write_html(args, maps, clamps, image_size, power, views, latent, model,
                           metrics, target=html[1])
    with staged_output(html[1], PROG, html[2]) as tmp:
        _write_html(args, maps, clamps, image_size, power, views, latent, model, metrics,
                    target=tmp / "index.html")
    return html[1] / "index.html"


def _html_only(args, html, maps, clamps, image_size, power, views, latent, model, t0,
               metrics=None):
    path = _emit_html(html, args, maps, clamps, image_size, power, views, latent, model,
                      metrics)
    if not args.quiet:
        print(f"{PROG}: viewer with {len(views)} views at {maps.shape[-1]}x{maps.shape[-2]} -> "
              f"{path} ({time.perf_counter() - t0:.2f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mgan-render``."""
    command, argv = split_command(sys.argv[1:] if argv is None else argv, SUBCOMMANDS, "render")
    if command != "render":
        from . import cli_latent
        parser = cli_latent.parser(command)
        args = parser.parse_args(argv)
        setup_logging(args.verbose, quiet=args.quiet or not args.verbose)
        return run_cli(f"{PROG} {command}", lambda: cli_latent.COMMANDS[command](args))
    parser = _render_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, quiet=args.quiet or not args.verbose)
    return run_cli(PROG, lambda: render_command(args))


if __name__ == "__main__":
    sys.exit(main())
