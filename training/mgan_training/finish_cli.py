"""``python -m mgan_training.finish_cli SNAPSHOT --out MODEL.pt``: a snapshot as a model.

Training stores the paper's two initial latents (``mean``, ``low_roughness``) in its checkpoint
only when a run finishes; the snapshots of a run that goes on, or was stopped, have only the
mean, and a fit through one would embed the low-roughness start itself each time (with fewer
steps). This computes them from the snapshot's G_ema exactly as a finished run does
(:func:`mgan_training.latents.compute_initial_latents`, the run's ``latent_steps``) and writes
the checkpoint again with them, everything else unchanged (it still resumes training).
``--samples FILE`` also writes the run's sample sheet of it (the fixed latents of the run's
seed, as training draws them; PNG or JPEG), the picture of a model card.

Bad input prints one line ``PROG: error: ...`` and exits 2; nothing is written then.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli, setup_logging
from mgan_runtime.errors import MganError

from .checkpoint import generator_from_checkpoint, load_checkpoint, write_checkpoint
from .device import flush_denormals
from .latents import compute_initial_latents
from .train.config import TrainConfig
from .train.loop import sample_latents, sample_maps
from .train.outputs import write_sheet

PROG = "python -m mgan_training.finish_cli"
DEFAULT_STEPS = 200        # TrainConfig.latent_steps of the presets


def finish(snapshot: Path, out: Path, steps: int | None = None, force: bool = False) -> dict:
    """Compute the initial latents of ``snapshot`` and write it with them to ``out``; returns
    ``{"steps", "latents"}``."""
    if out.exists() and not force and out.resolve() != snapshot.resolve():
        raise MganError(f"{out} exists (--force to replace it)")
    ck = load_checkpoint(snapshot)             # validates: format, configs, tensors
    G = generator_from_checkpoint(ck, "G_ema", str(snapshot)).eval()
    if steps is None:
        train_config = (ck.get("training_options") or {}).get("train_config") or {}
        steps = int(train_config.get("latent_steps", DEFAULT_STEPS))
    if steps < 0:
        raise MganError(f"--steps must be >= 0, found {steps}")
    torch.manual_seed(0)                       # the same latents every time
    latents = compute_initial_latents(G, steps=steps)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_checkpoint(out, {**ck, "latents": latents})
    return {"steps": steps, "latents": sorted(latents)}


def check_samples_target(path: Path, force: bool) -> None:
    """Refuse a sample sheet that could not be written, before anything is: an image type
    other than PNG or JPEG, a missing folder, an existing file without ``force``."""
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise MganError(f"--samples {path}: expected a .png or .jpg file")
    if not path.parent.is_dir():
        raise MganError(f"--samples {path}: folder {path.parent} does not exist")
    if path.exists() and not force:
        raise MganError(f"--samples {path} exists (--force to replace it)")


def write_samples(checkpoint: Path, path: Path) -> Path:
    """Write the sample sheet of ``checkpoint``'s G_ema at its run's fixed sample latents (seed
    and number of rows from its training options) to ``path``."""
    ck = load_checkpoint(checkpoint)
    G = generator_from_checkpoint(ck, "G_ema", str(checkpoint)).eval()
    train_config = (ck.get("training_options") or {}).get("train_config") or {}
    defaults = TrainConfig()                   # a checkpoint without its options: mgan-train's
    latents = sample_latents(G.config, int(train_config.get("seed", defaults.seed)),
                             int(train_config.get("num_samples", defaults.num_samples)))
    write_sheet(path, sample_maps(G, latents))
    return path


def build_parser() -> ArgParser:
    p = ArgParser(prog=PROG, description="Store the paper's two initial latents in a training "
                  "snapshot, as a finished run does, so that it serves as a model.")
    p.add_argument("snapshot", metavar="SNAPSHOT", help="a checkpoint of mgan-train")
    p.add_argument("--out", required=True, help="the checkpoint to write (may be SNAPSHOT)")
    p.add_argument("--steps", type=int, help="embedding steps of the low-roughness latent "
                   "(default: the run's latent_steps)")
    p.add_argument("--samples", metavar="FILE", help="also write the sample sheet of --out "
                   "(the run's fixed sample latents; .png or .jpg)")
    p.add_argument("--force", action="store_true", help="replace --out (and --samples) if it "
                   "exists")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args

    def body() -> int:
        setup_logging(0, args.quiet)
        flush_denormals()
        if args.samples:
            check_samples_target(Path(args.samples), args.force)
        res = finish(Path(args.snapshot), Path(args.out), args.steps, args.force)
        if not args.quiet:
            print(f"{PROG}: {args.out}: initial latents {', '.join(res['latents'])} "
                  f"({res['steps']} steps)")
        if args.samples:
            write_samples(Path(args.out), Path(args.samples))
            if not args.quiet:
                print(f"{PROG}: wrote {args.samples}")
        return 0
    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
