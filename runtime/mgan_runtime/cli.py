"""``mgan-render``: materials on machines without torch (onnxruntime + the numpy renderer).

    mgan-render SOURCE --capture DIR --out OUT                  re-render at a capture's views
    mgan-render SOURCE --views grid3x3 [--save-capture] --out OUT    synthetic flash views
    mgan-render LATENT.npz --model BUNDLE --out OUT [--views orbit] [--video relight.mp4] [--gltf]
    mgan-render SOURCE [--capture DIR | --views grid3x3] --html OUT     the viewer OUT/index.html
    mgan-render sample --model BUNDLE --seeds 0-7 [--truncation 0.7] --out OUT
    mgan-render morph A.npz B.npz --model BUNDLE --steps 9 --out OUT
    mgan-render vary LATENT.npz --model BUNDLE --seeds 0-7 --keep coarse|fine --out OUT
    mgan-render refine LATENT.npz --capture DIR --out OUT
    mgan-render tile MAPS --out OUT                         tileable maps, tiled preview, seams
    mgan-render render sample --views grid3x3 --out OUT     a SOURCE named like a sub-command

SOURCE is any map input that :func:`mgan_runtime.mapio.load_maps` reads, or a latent.npz
(decoded with ``--model``, or its stored maps when no model is given). Renders at capture
views go to ``OUT/NN.png`` with ``compare.png`` (photos above renders) and ``metrics.json``:
per-view RMSE and SSIM in gamma space when there are photos, and the seam measure of the maps
(:func:`mgan_runtime.seams.seam_scores`) whenever maps are written.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import cli_latent, cli_tile
from .capture import (
    DEFAULT_LIGHT_POWER,
    PREVIEW_IMAGE_SIZE,
    Capture,
    check_capture_target,
    grid_views,
    load_capture,
    orbit_views,
    save_capture,
)
from .cli_common import (
    add_force,
    is_latent_file,
    latent_maps,
    load_model,
    single_material,
    video_target,
    write_video_file,
)
from .cliutil import ArgParser, parse_cli, pop_command, run_cli, setup_logging
from .errors import MganError
from .fileio import resize, write_image, write_json
from .gltf import write_gltf
from .latent import Latent, latent_clamps, load_latent
from .mapio import load_maps, save_maps
from .maps import CLAMP_PRESETS, FULL_RANGE, Clamps, clamp
from .model import Model
from .outputs import check_new_file, check_target, is_within, staged_output
from .preview import image_grid, relight_positions, view_metrics
from .render import render_flash
from .seams import seam_scores
from .viewer import ViewerView, write_viewer

log = logging.getLogger(__name__)

PROG = "mgan-render"
DEFAULT_COMMAND = "render"


def build_parser() -> ArgParser:
    """The parser of ``mgan-render``: the default command ``render`` and the latent-space
    sub-commands of :mod:`mgan_runtime.cli_latent`."""
    names = ", ".join([*cli_latent.COMMANDS, "tile"])
    parser = ArgParser(
        prog=PROG, description="Render a material (maps or latent.npz) at a capture's views or "
        f"at synthetic flash views ({PROG} SOURCE ...), or work in a model's latent space "
        f"({names}; {PROG} COMMAND --help).",
        epilog="A SOURCE named like a sub-command (a maps folder called 'sample'): name the "
        f"default command, '{PROG} render sample ...', or write the path as './sample'.")
    commands = parser.add_subparsers(default=DEFAULT_COMMAND, title="commands")
    add_render_parser(commands)
    cli_latent.add_parsers(commands)
    cli_tile.add_parser(commands)
    return parser


# --------------------------------------------------------------------------------------------
# mgan-render SOURCE


def add_render_parser(commands) -> ArgParser:
    """Add the default command, ``render`` (``mgan-render SOURCE ...``), to the sub-parsers
    action ``commands``; its errors are reported as ``mgan-render``'s."""
    p = commands.add_parser(
        DEFAULT_COMMAND, prog=PROG, help="(the default) render maps or a latent.npz at a "
        "capture's views or at synthetic flash views",
        description="Render a material (maps or latent.npz) at a capture's views or at "
        "synthetic flash views.",
        epilog="A SOURCE named like a sub-command (a maps folder called 'sample'): name the "
        f"default command, '{PROG} render sample ...', or write the path as './sample'.")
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


@dataclass
class Material:
    """What ``render`` draws: maps ``[9, R, R]`` in [-1, 1], the value ranges they are drawn
    with, and the latent and model they were decoded from (``None`` for a set of maps)."""

    maps: np.ndarray
    clamps: Clamps
    latent: Latent | None = None
    model: Model | None = None

    @property
    def resolution(self) -> int:
        return int(self.maps.shape[-1])


@dataclass
class Targets:
    """Where ``render`` writes, checked before any work: OUT (``None`` with ``--html``
    alone) and how it is replaced, the video (a path inside OUT or an absolute one) and the
    viewer page (see :func:`_html_target`)."""

    out: Path | None = None
    mode: str | None = None
    video_rel: Path | None = None
    video_abs: Path | None = None
    html: tuple | None = None


@dataclass
class Views:
    """The rendered views: the main ones (a capture's, a latent's fitted views, or
    ``--views``) with the photos and their metrics when there are photos, and the novel
    views of ``--views`` beside main views of their own."""

    cap: Capture
    photos: np.ndarray | None
    renders: np.ndarray
    metrics: dict | None
    synthetic: Capture | None
    novel: np.ndarray | None


def check_render_args(args: argparse.Namespace) -> None:
    """Refuse impossible numbers and combinations of options before anything is read."""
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
    if args.capture and args.out and \
            Path(args.capture).resolve() == Path(args.out).resolve():
        raise MganError("--out must not be the --capture folder (its photos would be "
                        "overwritten)")


def render_command(args: argparse.Namespace) -> int:
    """``mgan-render SOURCE``: render at the main views (and ``--views``), write OUT and/or
    the viewer page; every target is checked before any work."""
    check_render_args(args)
    t0 = time.perf_counter()
    targets = _render_targets(args)
    material = _load_material(args)
    cap, photos = _main_views(args, material)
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
        return _html_only(args, targets.html, material, size, power, [], t0)
    if cap is None and synthetic is None:
        raise MganError("give --capture DIR (render its views) or --views grid3x3|orbit"
                        + (" (this latent stores no capture geometry)"
                           if material.latent is not None else ""))
    if cap is None:
        cap, synthetic = synthetic, None
    if args.save_capture and photos is not None:
        raise MganError("--save-capture writes synthetic renders as a capture: use it with "
                        "--views, not --capture")
    if args.save_capture:
        check_capture_target(args.out, cap.num_views)   # refuse before any work is written

    views = _render_views(material, cap, photos, synthetic)
    frames = _relight_frames(args, material, views, power) if args.video else None
    html_views = None
    if args.html:
        html_views = _html_views(views)
        if not args.out:
            return _html_only(args, targets.html, material, cap.image_size, cap.light_power,
                              html_views, t0, views.metrics)
    written = _write_outputs(args, targets, material, views, frames, html_views)
    if not args.quiet:
        _print_summary(targets.out, material, views, written, t0)
    return 0


def _render_targets(args: argparse.Namespace) -> Targets:
    """OUT, the video and the viewer page, checked (see mgan_runtime.outputs)."""
    targets = Targets()
    inputs = [Path(args.source), args.capture, args.model or os.environ.get("MGAN_MODEL")]
    if args.out:
        targets.out = Path(args.out)
        targets.mode = check_target(targets.out, PROG, force=args.force, inputs=inputs)
        if args.video:
            targets.video_rel, targets.video_abs = video_target(targets.out, args.video)
    # the viewer page: inside OUT (staged with it), a new .html file, or a folder of its own
    # under the same rule as OUT; all checked before any work
    if args.html:
        targets.html = _html_target(Path(args.html), targets.out, args.force, inputs)
    return targets


def _load_material(args: argparse.Namespace) -> Material:
    """The maps of SOURCE: a set of maps as they are, or a latent (decoded by the model, or
    its stored maps), with the clamps of ``--clamps``, else the latent's, else none."""
    source = Path(args.source)
    latent, model = None, None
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
        (latent_clamps(latent, model) if latent is not None else FULL_RANGE)
    return Material(maps, clamps, latent, model)


def _main_views(args: argparse.Namespace, material: Material) -> tuple:
    """``(capture, photos)`` of the main views: a capture's (with its photos), else the
    latent's fitted views (no photos), else ``(None, None)``."""
    if args.capture:
        cap = load_capture(args.capture, material.resolution)
        return cap, cap.images
    latent = material.latent
    if latent is not None and latent.has_geometry():
        pos = np.asarray(latent.camera_pos, np.float64)
        light = np.asarray(latent.light_pos if latent.light_pos is not None else pos)
        cap = Capture(np.zeros((len(pos), 3, 1, 1), np.float32), pos, light,
                      latent.light_power if latent.light_power is not None
                      else np.full(3, DEFAULT_LIGHT_POWER), latent.image_size,
                      source=f"{args.source} (fitted views)")
        return cap, None
    return None, None


def _render_views(material: Material, cap: Capture, photos, synthetic) -> Views:
    renders = render_flash(material.maps, cap.camera_pos, cap.light_pos, cap.light_power,
                           cap.image_size, clamps=material.clamps)
    metrics = view_metrics(photos, renders, cap.names) if photos is not None else None
    novel = render_flash(material.maps, synthetic.camera_pos, synthetic.light_pos,
                         synthetic.light_power, synthetic.image_size, clamps=material.clamps) \
        if synthetic is not None else None
    return Views(cap, photos, renders, metrics, synthetic, novel)


def _relight_frames(args: argparse.Namespace, material: Material, views: Views, power):
    """The frames of ``--video`` (the flash moves over the sample), as a function that
    renders them 12 at a time while the video is written."""
    cap = views.cap
    dist = float(np.mean(cap.camera_pos[:, 2])) \
        if views.photos is not None or material.latent is not None else args.distance
    vpos = relight_positions(args.frames, dist, 0.5 * cap.image_size)

    def frames():
        for i in range(0, len(vpos), 12):
            yield from render_flash(material.maps, vpos[i:i + 12], vpos[i:i + 12], power,
                                    cap.image_size, clamps=material.clamps)
    return frames


def _write_outputs(args: argparse.Namespace, targets: Targets, material: Material,
                   views: Views, frames, html_views) -> list[str]:
    """Write OUT (into a sibling renamed at the end), the video and the viewer page; the
    extra outputs written, for the summary line."""
    out, html = targets.out, targets.html
    cap = views.cap
    html_in_out = html is not None and html[0] == "in_out"
    with staged_output(out, PROG, targets.mode) as tmp:
        written = _write_render(tmp, args, material, views)
        if frames is not None:
            got = write_video_file(tmp / targets.video_rel if targets.video_rel
                                   else targets.video_abs, frames)
            written.append(str(out / got.relative_to(tmp)) if targets.video_rel else str(got))
        if html_in_out:          # the page is part of OUT: staged with it
            got = _write_html(args, material, cap.image_size, cap.light_power, html_views,
                              views.metrics, target=tmp / html[1])
            written.append(str(out / got.relative_to(tmp)))
    if html is not None and not html_in_out:
        written.append(str(_emit_html(html, args, material, cap.image_size, cap.light_power,
                                      html_views, views.metrics)))
    return written


def _print_summary(out: Path, material: Material, views: Views, written: list[str],
                   t0: float) -> None:
    res = material.resolution
    extra = f"; also {', '.join(written)}" if written else ""
    print(f"{PROG}: {len(views.renders)} views at {res}x{res} -> {out} "
          f"({time.perf_counter() - t0:.2f} s){extra}")
    metrics = views.metrics
    if metrics is not None:
        for v in metrics["views"]:
            print(f"  view {v['view']}: RMSE {v['rmse']:.4f}  SSIM {v['ssim']:.4f}")
        print(f"  mean: RMSE {metrics['mean_rmse']:.4f}  SSIM {metrics['mean_ssim']:.4f}")


def _write_render(out: Path, args: argparse.Namespace, material: Material,
                  views: Views) -> list[str]:
    maps, clamps, cap = material.maps, material.clamps, views.cap
    renders, photos, metrics, novel = views.renders, views.photos, views.metrics, views.novel
    written = []
    if args.save_capture:
        save_capture(out, Capture(renders, cap.camera_pos, cap.light_pos, cap.light_power,
                                  cap.image_size, source=str(out)), bits=args.bits)
        # ground truth: what was rendered (clamped), 16-bit, not re-quantized to 8 bits
        save_maps(out / "maps", clamp(maps, clamps), bits=16, clamps=clamps)
    else:
        for name, img in zip(cap.names, renders):
            write_image(out / f"{name}.png", img, bits=args.bits)
        if material.latent is not None:
            save_maps(out / "maps", maps, clamps=clamps)
            save_maps(out / "maps16", maps, bits=16, clamps=clamps)
            written.append("maps/, maps16/")
    rows = [list(photos), list(renders)] if photos is not None else \
        [list(renders[i:i + 3]) for i in range(0, len(renders), 3)] if len(renders) == 9 \
        else [list(renders)]
    write_image(out / "compare.png", image_grid(rows))
    if metrics is not None or args.save_capture or material.latent is not None:
        # the views' errors (with photos) and the seam measure of the maps (mgan_runtime.seams)
        metrics = dict(metrics or {})
        metrics.update({"source": str(args.source), "capture": str(args.capture),
                        "resolution": material.resolution, "clamps": clamps.to_dict(),
                        "seams": seam_scores(clamp(maps, clamps))})
        write_json(out / "metrics.json", metrics)
    if novel is not None:
        for i, img in enumerate(novel):
            write_image(out / "novel" / f"{i:02d}.png", img, bits=args.bits)
        write_image(out / "novel.png", image_grid([list(novel[i:i + 4])
                                                   for i in range(0, len(novel), 4)]))
        written.append("novel/")
    if args.gltf:
        got = write_gltf(out / "gltf", maps, cap.image_size, clamps=clamps)
        written.append(got.relative_to(out).as_posix())
    return written


def _html_views(views: Views) -> list[ViewerView]:
    """The views of the viewer page: the main views (with photos and metrics when there are
    photos), then the novel views of ``--views``."""
    cap, photos, metrics = views.cap, views.photos, views.metrics
    out = []
    for i, name in enumerate(cap.names):
        m = metrics["views"][i] if metrics is not None else {}
        out.append(ViewerView(name, cap.camera_pos[i], cap.light_pos[i],
                              photos[i] if photos is not None else None, views.renders[i],
                              "view", m.get("rmse"), m.get("ssim")))
    synthetic = views.synthetic
    if synthetic is not None:
        for i in range(synthetic.num_views):
            out.append(ViewerView(f"novel {i:02d}", synthetic.camera_pos[i],
                                  synthetic.light_pos[i], None, views.novel[i], "view"))
    return out


def _write_html(args: argparse.Namespace, material: Material, image_size, power, views,
                metrics=None, target=None) -> Path:
    latent, model, clamps = material.latent, material.model, material.clamps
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
    return write_viewer(target if target is not None else args.html, material.maps,
                        image_size=image_size, light_power=power, views=views, clamps=clamps,
                        title=title, source=str(args.source), info=info)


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


def _emit_html(html: tuple, args: argparse.Namespace, material: Material, image_size, power,
               views, metrics=None) -> Path:
    """Write the page to a target of :func:`_html_target` (not one inside OUT)."""
    if html[0] == "file":
        return _write_html(args, material, image_size, power, views, metrics, target=html[1])
    with staged_output(html[1], PROG, html[2]) as tmp:
        _write_html(args, material, image_size, power, views, metrics,
                    target=tmp / "index.html")
    return html[1] / "index.html"


def _html_only(args: argparse.Namespace, html: tuple, material: Material, image_size, power,
               views, t0: float, metrics=None) -> int:
    path = _emit_html(html, args, material, image_size, power, views, metrics)
    if not args.quiet:
        maps = material.maps
        print(f"{PROG}: viewer with {len(views)} views at {maps.shape[-1]}x{maps.shape[-2]} -> "
              f"{path} ({time.perf_counter() - t0:.2f} s)")
    return 0


COMMANDS = {DEFAULT_COMMAND: render_command, **cli_latent.COMMANDS,
            "tile": cli_tile.tile_command}


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mgan-render``."""
    parser = build_parser()
    args = parse_cli(parser, argv)
    if isinstance(args, int):
        return args
    command, prog = pop_command(parser, args)
    setup_logging(args.verbose, quiet=args.quiet or not args.verbose)
    return run_cli(prog, lambda: COMMANDS[command](args))


if __name__ == "__main__":
    sys.exit(main())
