"""``mgan-capture``: raw phone flash photos in the printed marker frame -> a capture folder.

    mgan-capture frame --size 10 --out frame.png          # or frame.pdf; --paper a4|letter|a3
    mgan-capture RAW_DIR --size 10.7 --depth 0.1 --out CAPTURE_DIR [--intrinsics FILE]
                 [--flash-offset X,Y[,Z]] [--resolution 1024] [--crop 0.64] [--lens simple]
    mgan-capture capture frame --size 10.7 ...             # a RAW_DIR named like the sub-command

``--size`` is the side of the printed marker square in cm: from the outer (left) edge of tag 0
to the outer (right) edge of tag 4, measured on the print. ``--depth`` is how far the material
surface lies below the marker paper, cm (negative when it lies above, as for a sample placed
on the printed page). CAPTURE_DIR gets the txt-format capture (``00.png ...``,
``camera_pos.txt``, ``light_pos.txt``, ``light_power.txt``, ``image_size.txt``; 16-bit PNG
when the photos are 16-bit), ``montage.png``, ``overlays/<photo>.jpg`` and
``capture_report.json``; the per-photo reprojection errors and the photos left out (with
why) are printed. Nothing is written when the command fails (one line on stderr, exit 2).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

from . import markers, rectify
from .capture import DEFAULT_LIGHT_POWER
from .cliutil import ArgParser, parse_cli, pop_command, progress_bar, run_cli, setup_logging
from .errors import MarkerError
from .outputs import check_target, staged_output

log = logging.getLogger(__name__)

PROG = "mgan-capture"


def _floats(text: str, what: str, counts=(2, 3)) -> tuple:
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise MarkerError(f"{what}: expected numbers like '1.2,0', found {text!r}") from None
    if len(vals) not in counts or not all(math.isfinite(v) for v in vals):
        raise MarkerError(f"{what}: expected {' or '.join(map(str, counts))} finite numbers, "
                          f"found {text!r}")
    return vals + (0.0,) * (3 - len(vals))


def build_parser() -> ArgParser:
    """The parser of ``mgan-capture``: the default command ``capture`` (``mgan-capture RAW_DIR
    ...``) and ``frame``."""
    parser = ArgParser(
        prog=PROG, description="Calibrate raw flash photos of a sample inside the printed "
        f"marker frame and write a rectified capture folder ({PROG} RAW_DIR ...), or make the "
        f"frame to print ({PROG} frame ...; {PROG} COMMAND --help).",
        epilog=f"A photo folder called 'frame': name the default command, '{PROG} capture "
        f"frame ...', or write './frame'.")
    commands = parser.add_subparsers(default="capture", title="commands")
    _add_capture_parser(commands)
    _add_frame_parser(commands)
    return parser


def _add_frame_parser(commands) -> None:
    p = commands.add_parser(
        "frame", help="write the marker frame to print",
        description="Write a print-ready page with the 16-tag AprilTag 36h11 frame (the "
        "authors' layout) and a 10 cm ruler to check the print scale.")
    p.add_argument("--size", type=float, required=True,
                   help="side of the marker square (outer tag edges), cm")
    p.add_argument("--out", required=True, help="output file, .png (300 dpi tagged) or .pdf")
    p.add_argument("--paper", default="a4", choices=sorted(markers.PAPER_MM), help="paper (a4)")
    p.add_argument("--dpi", type=int, default=300, help="print resolution (300)")
    p.add_argument("--crop", type=float, default=markers.DEFAULT_CROP,
                   help="working crop as a fraction of --size, marked on the page (0.64)")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")


def _add_capture_parser(commands) -> None:
    p = commands.add_parser(
        "capture", prog=PROG, help="(the default) raw photos -> a capture folder",
        description="Calibrate raw flash photos of a sample inside the printed marker frame "
        f"and write a rectified capture folder. '{PROG} frame --help' makes the frame.",
        epilog="A wrong --size cannot be detected from the photos (scale ambiguity): camera "
        "positions and image_size scale with it, which leaves every direction unchanged and "
        "acts like a light power off by the squared ratio. Measure the printed square. A photo "
        f"folder called 'frame': name the default command, '{PROG} capture frame ...', or "
        "write './frame'.")
    p.add_argument("raw_dir", metavar="RAW_DIR", help="folder of JPEG/PNG/TIFF photos, taken "
                   "with the flash; used in name order")
    p.add_argument("--size", type=float, required=True,
                   help="side of the printed marker square (outer tag edges), cm")
    p.add_argument("--depth", type=float, required=True,
                   help="material surface below the marker paper, cm (negative: above it)")
    p.add_argument("--out", required=True, help="capture folder to write")
    p.add_argument("--intrinsics", metavar="FILE",
                   help="camera JSON (camera_matrix, distortion, image_size; an earlier "
                        "capture_report.json works) instead of calibrating from the photos")
    p.add_argument("--flash-offset", metavar="X,Y[,Z]", default="0,0",
                   help="flash minus lens in cm, camera frame of the photo as displayed: +X "
                        "right, +Y up, +Z towards the scene (0,0)")
    p.add_argument("--resolution", type=int, default=1024, help="rectified image side, px "
                   "(1024)")
    p.add_argument("--crop", type=float, default=markers.DEFAULT_CROP,
                   help="crop side as a fraction of --size (0.64 = the authors' 1024/1600); "
                        "image_size = crop * size")
    p.add_argument("--light-power", type=float, default=DEFAULT_LIGHT_POWER,
                   help="flash intensity written to light_power.txt (1500)")
    p.add_argument("--lens", default="simple", choices=rectify.LENS_MODELS,
                   help="lens model to calibrate: simple (f, k1, k2, centred principal point) "
                        "or full (OpenCV's 5 coefficients, free principal point)")
    p.add_argument("--min-markers", type=int, default=4, help="fewest tags per photo (4)")
    p.add_argument("--max-reprojection", type=float, default=2.0,
                   help="largest RMS reprojection error of a kept photo, px (2)")
    p.add_argument("--max-blur", type=float, default=2.5,
                   help="largest tag-edge width, in px of a 256 px crop (2.5)")
    p.add_argument("--max-saturated", type=float, default=0.5,
                   help="leave out photos with more of the crop clipped (default 0.5: only "
                   "gross over-exposure; photos with over 5%% clipped are kept with a warning, "
                   "since the image model clamps highlights as the camera does)")
    p.add_argument("--force", "--overwrite", dest="overwrite", action="store_true",
                   help="replace --out when it holds an earlier output of mgan-capture (only "
                   "then: raw photos and other folders are never written into)")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")


def frame_command(args) -> int:
    path = markers.write_frame(args.out, markers.FrameConfig(
        size=args.size, paper=args.paper, dpi=args.dpi, crop=args.crop))
    print(f"wrote {path}: {args.size:g} cm AprilTag 36h11 frame on {args.paper.upper()} at "
          f"{args.dpi} dpi; print at 100 % and check the 10 cm ruler")
    return 0


def _progress():
    """Per-stage bars on a terminal, else (None, None) (the pipeline logs a line per photo)."""
    if not sys.stderr.isatty():
        return None, None
    bars = {}

    def update(stage, done, total):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = progress_bar(total, stage, unit="photo")
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    def close():
        for bar in bars.values():
            bar.close()
    return update, close


def _check_out_dir(out: Path, overwrite: bool, inputs=()) -> str:
    """``check_target`` of mgan_runtime.outputs: a new folder, or an earlier capture of ours
    with --force; never the raw photo folder."""
    return check_target(out, PROG, force=overwrite, inputs=inputs, error=MarkerError)


def capture_command(args) -> int:
    t0 = time.perf_counter()
    config = rectify.RectifyConfig(
        size=args.size, depth=args.depth, resolution=args.resolution, crop=args.crop,
        flash_offset=_floats(args.flash_offset, "--flash-offset"),
        light_power=args.light_power, lens_model=args.lens, min_markers=args.min_markers,
        max_reprojection_px=args.max_reprojection, max_blur=args.max_blur,
        max_saturated=args.max_saturated).validate()
    out = Path(args.out)
    mode = _check_out_dir(out, args.overwrite, [args.raw_dir])
    intrinsics = rectify.load_intrinsics(args.intrinsics) if args.intrinsics else None
    files = rectify.list_photos(args.raw_dir)
    update, close = _progress()
    if update is not None:
        logging.getLogger(rectify.__name__).setLevel(logging.WARNING)
    try:
        result = rectify.process_raw_photos(files, config, intrinsics, progress=update)
    finally:
        if close:
            close()
    with staged_output(out, PROG, mode) as tmp:   # an earlier capture is replaced as a whole
        rectify.write_raw_capture(tmp, result)

    rep = result.report
    K = rep.intrinsics.K
    src = ("calibrated from the photos, RMS "
           f"{rep.calibration_rms_px:.2f} px" if rep.calibration_rms_px is not None
           else f"from {rep.intrinsics.source}")
    print(f"camera: f = {K[0, 0]:.1f} px, centre ({K[0, 2]:.1f}, {K[1, 2]:.1f}), "
          f"distortion {', '.join(f'{v:.4f}' for v in rep.intrinsics.dist[:5])} ({src})")
    for p in rep.photos:
        if p.status == "used":
            x, y, z = p.camera_pos
            print(f"  {p.index:02d} {p.file}: {len(p.markers)} markers, reprojection "
                  f"{p.reprojection_px:.2f} px, camera ({x:.2f}, {y:.2f}, {z:.2f}) cm")
        else:
            print(f"  -- {p.file}: left out: {p.reason}")
    # rep.warnings were logged on stderr by the pipeline
    print(f"wrote {out}: {len(rep.used)} of {len(rep.photos)} photos, "
          f"{config.resolution} px, image_size {rep.image_size:.4g} cm "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


COMMANDS = {"capture": capture_command, "frame": frame_command}


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mgan-capture``."""
    parser = build_parser()
    args = parse_cli(parser, argv)
    if isinstance(args, int):
        return args
    command, prog = pop_command(parser, args)
    setup_logging(quiet=args.quiet)
    return run_cli(prog, lambda: COMMANDS[command](args))


if __name__ == "__main__":
    sys.exit(main())
