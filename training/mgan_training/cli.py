"""Command-line tools of the torch side.

``mgan-import``: the authors' MaterialGAN weights and latent files -> our checkpoint.
"""

from __future__ import annotations

import logging
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli
from mgan_runtime.errors import MganError

from .checkpoint import write_checkpoint
from .legacy import import_official

PROG = "mgan-import"


def _is_torch_file(path: Path) -> bool:
    """A file ``torch.save`` wrote (a zip archive holding ``data.pkl``): what --force may
    replace."""
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith("/data.pkl") or n == "data.pkl" for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def build_parser() -> ArgParser:
    p = ArgParser(
        prog=PROG,
        description="Convert the authors' MaterialGAN generator (materialgan.pth) and their "
                    "initial latents into a mgan-checkpoint file.",
        epilog="example: mgan-import materialgan.pth --latent-avg latent_avg_W+_256.pt "
               "--latent-const latent_const_W+_256.pt --noise-const latent_const_N_256.pt "
               "--out materialgan-256.pt",
    )
    p.add_argument("generator", metavar="MATERIALGAN_PTH", help="the authors' generator state dict")
    p.add_argument("--latent-avg", metavar="PT",
                   help="latent_avg_W+_256.pt -> latent 'mean' (default: w_avg of the generator)")
    p.add_argument("--latent-const", metavar="PT",
                   help="latent_const_W+_256.pt -> latent 'low_roughness' (with --noise-const)")
    p.add_argument("--noise-const", metavar="PT",
                   help="latent_const_N_256.pt, the noise of 'low_roughness'")
    p.add_argument("--out", metavar="CKPT", required=True, help="checkpoint to write")
    p.add_argument("--force", action="store_true", help="replace CKPT if it exists and is a "
                   "checkpoint (another kind of file is never replaced)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    return p


def check_out(out: Path, inputs: list[Path], force: bool) -> None:
    """Refuse a ``--out`` that is a folder, an input, a file without ``--force`` or a file
    that is not a checkpoint, or whose folder does not exist."""
    if out.is_dir():
        raise MganError(f"{out} is a folder, expected a file name")
    if out.exists() and not force:
        raise MganError(f"{out} exists (pass --force to overwrite it)")
    if not out.parent.is_dir():
        raise MganError(f"output folder {out.parent} does not exist")
    if any(out.resolve() == p.resolve() for p in inputs):
        raise MganError(f"--out {out} is one of the input files")
    if out.exists() and not _is_torch_file(out):
        raise MganError(f"{out} exists and is not a checkpoint: it is not replaced, --force "
                        f"or not; choose another --out")


def import_command(args) -> int:
    """Convert and write the checkpoint of ``mgan-import``; nothing is written on an error."""
    out = Path(args.out)
    inputs = [Path(p) for p in (args.generator, args.latent_avg, args.latent_const, args.noise_const)
              if p is not None]
    check_out(out, inputs, args.force)
    try:
        ckpt = import_official(args.generator, latent_avg=args.latent_avg,
                               latent_const=args.latent_const, noise_const=args.noise_const)
        write_checkpoint(out, ckpt)
    except OSError as exc:
        raise MganError(f"cannot write {out}: {exc.strerror or exc}") from None

    if not args.quiet:
        n = sum(v.numel() for k, v in ckpt["G_ema"].items() if k != "w_avg")
        cfg = ckpt["G_config"]
        print(f"wrote {out}: generator {cfg['resolution']} px, {cfg['img_channels']} channels, "
              f"{n:,} parameters; latents {', '.join(ckpt['latents'])}")
    return 0


def import_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mgan-import``; returns the exit status (0, or 2 on bad input).

    Errors print one line ``mgan-import: error: ...`` to stderr; nothing is written then.
    """
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_cli(PROG, lambda: import_command(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(import_main())
