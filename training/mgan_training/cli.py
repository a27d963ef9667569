"""Command-line tools of the torch side.

``mgan-import``: the authors' MaterialGAN weights and latent files -> our checkpoint.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from mgan_runtime.cliutil import ArgParser, parse_cli
from mgan_runtime.errors import MganError


def _fail(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


def _is_torch_file(path: Path) -> bool:
    """A file ``torch.save`` wrote (a zip archive holding ``data.pkl``): what --force may
    replace."""
    import zipfile
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith("/data.pkl") or n == "data.pkl" for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def _import_parser() -> argparse.ArgumentParser:
    p = ArgParser(
        prog="mgan-import",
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


def import_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mgan-import``; returns the exit status (0, or 2 on bad input).

    Errors print one line ``mgan-import: error: ...`` to stderr; nothing is written then.
    """
    prog = "mgan-import"
    parser = _import_parser()
    args = parse_cli(prog, parser, argv)
    if isinstance(args, int):
        return args
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    out = Path(args.out)
    inputs = [Path(p) for p in (args.generator, args.latent_avg, args.latent_const, args.noise_const)
              if p is not None]
    if out.is_dir():
        return _fail(prog, f"{out} is a folder, expected a file name")
    if out.exists() and not args.force:
        return _fail(prog, f"{out} exists (pass --force to overwrite it)")
    if not out.parent.is_dir():
        return _fail(prog, f"output folder {out.parent} does not exist")
    if any(out.resolve() == p.resolve() for p in inputs):
        return _fail(prog, f"--out {out} is one of the input files")
    if out.exists() and not _is_torch_file(out):
        return _fail(prog, f"{out} exists and is not a checkpoint: it is not replaced, "
                           f"--force or not; choose another --out")

    try:
        from .checkpoint import write_checkpoint
        from .legacy import import_official
        ckpt = import_official(args.generator, latent_avg=args.latent_avg,
                               latent_const=args.latent_const, noise_const=args.noise_const)
        write_checkpoint(out, ckpt)
    except MganError as exc:
        return _fail(prog, str(exc))
    except OSError as exc:
        return _fail(prog, f"cannot write {out}: {exc.strerror or exc}")

    if not args.quiet:
        n = sum(v.numel() for k, v in ckpt["G_ema"].items() if k != "w_avg")
        cfg = ckpt["G_config"]
        print(f"wrote {out}: generator {cfg['resolution']} px, {cfg['img_channels']} channels, "
              f"{n:,} parameters; latents {', '.join(ckpt['latents'])}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(import_main())
