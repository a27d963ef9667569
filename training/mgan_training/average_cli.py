"""``python -m mgan_training.average_cli SNAP SNAP [...] --out MEAN.pt``: the mean of several
snapshots' G_ema, as one checkpoint.

A run's G_ema already averages its generator over the last few kimg (EMA half-life 2.5 kimg),
yet the fits through snapshots a few kimg apart still differ by 10-40 % on single real captures,
in both directions. The mean of the snapshots' weights over a longer stretch (stochastic weight
averaging, Izmailov et al. 2018, here of snapshots of one run, which lie in one basin) keeps
what they share, or may: for the default model's run it did not help on the real captures
(docs/benchmarks.md). The written checkpoint is the newest snapshot (by its ``kimg``) with its G_ema
replaced by the mean of all the given snapshots' G_ema (float tensors; the others, if any, from
the newest); G, D, their optimizer states and counters are the newest snapshot's, so training
resumes from it as from that snapshot, with the EMA starting from the mean. The training options
record what was averaged (``averaged_G_ema``: each snapshot's kimg and file name). The initial
latents are dropped (they belong to another G_ema): give them with ``python -m
mgan_training.finish_cli``.

The snapshots must be of one architecture (generator configs equal). Bad input prints one line
``PROG: error: ...`` and exits 2; nothing is written then.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli, setup_logging
from mgan_runtime.errors import MganError

from .checkpoint import load_checkpoint, write_checkpoint

PROG = "python -m mgan_training.average_cli"


def average_checkpoints(checkpoints: Sequence[Mapping], names: Sequence[str]) -> dict:
    """The newest of ``checkpoints`` (:func:`~mgan_training.checkpoint.load_checkpoint` dicts,
    ``names`` their file names for the record) with the mean of all their G_ema, for
    :func:`~mgan_training.checkpoint.write_checkpoint`."""
    if len(checkpoints) < 2:
        raise MganError(f"averaging needs at least 2 snapshots, found {len(checkpoints)}")
    if len({ck["G_config"] for ck in checkpoints}) != 1:
        configs = sorted({ck["G_config"].summary() for ck in checkpoints})
        raise MganError(f"the snapshots are of different generators ({'; '.join(configs)})")
    for ck, name in zip(checkpoints, names):
        if ck.get("G_ema") is None:
            raise MganError(f"{name}: holds no G_ema")
    kimg = [float(ck.get("kimg", 0.0)) for ck in checkpoints]
    order = sorted(range(len(checkpoints)), key=kimg.__getitem__)
    newest = checkpoints[order[-1]]
    mean = {}
    for key, value in newest["G_ema"].items():
        if value.is_floating_point():
            stack = torch.stack([ck["G_ema"][key].to(torch.float64) for ck in checkpoints])
            mean[key] = stack.mean(dim=0).to(value.dtype)
        else:
            mean[key] = value.clone()
    opts = dict(newest.get("training_options") or {})
    opts["averaged_G_ema"] = [{"kimg": kimg[i], "file": names[i]} for i in order]
    return {**newest, "G_ema": mean, "training_options": opts, "latents": {}}


def build_parser() -> ArgParser:
    p = ArgParser(prog=PROG, description="Average the G_ema of several snapshots of one run "
                  "into one checkpoint (the newest snapshot's G, D and optimizer states).")
    p.add_argument("snapshots", metavar="SNAPSHOT", nargs="+", help="checkpoints of mgan-train")
    p.add_argument("--out", required=True, help="the checkpoint to write")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args

    def body() -> int:
        setup_logging(0, args.quiet)
        out = Path(args.out)
        if out.exists() and not args.force:
            raise MganError(f"{out} exists (--force to replace it)")
        paths = [Path(p) for p in args.snapshots]
        if len({p.resolve() for p in paths}) != len(paths):
            raise MganError("a snapshot is given twice")
        mean = average_checkpoints([load_checkpoint(p) for p in paths], [p.name for p in paths])
        out.parent.mkdir(parents=True, exist_ok=True)
        write_checkpoint(out, mean)
        if not args.quiet:
            kimg = [a["kimg"] for a in mean["training_options"]["averaged_G_ema"]]
            print(f"{PROG}: {out}: the mean G_ema of {len(kimg)} snapshots, {min(kimg):.1f} to "
                  f"{max(kimg):.1f} kimg")
        return 0
    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
