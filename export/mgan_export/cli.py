"""``mgan-export``: a generator checkpoint -> an ONNX model bundle.

    mgan-export CKPT --out BUNDLE [--name NAME] [--opset 17] [--tolerance 1e-4] [--force]

Bad input (a missing, truncated or other-architecture checkpoint, an existing ``--out``
without ``--force``, parity worse than the tolerance) gives one line
``mgan-export: error: ...`` on stderr and exit status 2; nothing is written then.
"""

from __future__ import annotations

import os
import sys

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli, setup_logging
from mgan_runtime.errors import ModelError
from mgan_runtime.maps import CLAMP_PRESETS

PROG = "mgan-export"


def build_parser() -> ArgParser:
    ap = ArgParser(
        prog=PROG,
        description="Export a MaterialGAN checkpoint (ours or the authors' materialgan.pth) "
                    "into a model bundle: mapping.onnx, synthesis.onnx, w_stats.npz, "
                    "manifest.json. onnxruntime is compared with torch at batch 1 and 3; "
                    "the export fails when they differ by more than the tolerance.")
    ap.add_argument("checkpoint", metavar="CKPT", help="checkpoint file (.pt / .pth)")
    ap.add_argument("--out", required=True, metavar="BUNDLE", help="bundle folder to create")
    ap.add_argument("--name", default=None,
                    help="bundle name recorded in the manifest (default: the folder name)")
    ap.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    ap.add_argument("--tolerance", type=float, default=1e-4,
                    help="max abs error onnxruntime vs torch accepted (default 1e-4)")
    ap.add_argument("--clamps", choices=tuple(CLAMP_PRESETS), default="paper",
                    help="map value ranges recorded for the runtime (paper: roughness "
                         "[-0.3, 1]; new: [-0.5, 0.5]; full: none)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the parity inputs")
    ap.add_argument("--force", action="store_true", help="replace an existing bundle at --out "
                    "(only a bundle holding nothing but its own files; other folders never)")
    ap.add_argument("-q", "--quiet", action="store_true", help="only errors")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mgan-export``; returns the exit status."""
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args
    setup_logging(args.verbose, args.quiet)

    def body() -> int:
        if os.path.lexists(args.out) and not args.force:
            raise ModelError(f"{args.out}: already exists (pass --force to replace it)")
        # torch takes seconds to import: only after the arguments and --out are checked
        from .onnx_export import export_bundle
        man = export_bundle(args.checkpoint, args.out, name=args.name, opset=args.opset,
                            tolerance=args.tolerance, seed=args.seed,
                            clamps=CLAMP_PRESETS[args.clamps], force=args.force)
        if not args.quiet:
            print(f"{args.out}: bundle {man['name']} ({man['resolution']} px, "
                  f"parity {man['parity']['max_abs_error']:.2e})")
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
