"""``mgan-train``: StyleGAN2 training of the SVBRDF generator (see :mod:`mgan_training.train`).

Examples::

    mgan-train --data procedural --config small --kimg 200 --outdir runs
    mgan-train --data mix:procedural,/data/materials --config paper --batch 32 --outdir runs
    mgan-train --outdir runs --resume auto            # continue the newest run under runs/
    torchrun --nproc_per_node 8 -m mgan_training.train_cli --data procedural --config paper ...

A fresh run writes to ``OUTDIR/NNNNN-CONFIG-DATA/``, marked ``.incomplete`` (see
:mod:`mgan_runtime.outputs`) until it stops cleanly (done, or SIGINT / SIGTERM with
``latest.pt`` written); a killed run keeps the mark and ``--resume`` continues it.
``--resume PATH`` continues in the run folder that holds PATH (or, for a checkpoint outside a
run folder, starts a new run from its weights and counters); ``--resume auto`` takes
``OUTDIR/latest.pt`` or the newest run under OUTDIR with a ``latest.pt``, and starts afresh
when there is none (for requeued cluster jobs).
SIGINT / SIGTERM stop after the current step and write ``latest.pt``.

Bad input (an unreadable dataset, a checkpoint of another architecture, a truncated file, an
impossible option) prints one line ``mgan-train: error: ...`` and exits with status 2 before
anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed
from tqdm import tqdm

from mgan_runtime.cliutil import ArgParser, parse_cli, run_cli, setup_logging
from mgan_runtime.errors import CheckpointError, MganError
from mgan_runtime.fileio import write_json
from mgan_runtime.outputs import begin_incomplete, check_target, files_under, finish_incomplete
from mgan_runtime.sysinfo import retain_freed_memory

from .checkpoint import load_checkpoint
from .device import PRECISIONS, flush_denormals
from .networks import PADDINGS, DiscriminatorConfig, GeneratorConfig
from .train import CONFIGS, TrainConfig, Trainer, dataset_name, init_distributed, open_dataset

PROG = "mgan-train"
log = logging.getLogger(__name__)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, found {text}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, found {text}")
    return v


def build_parser() -> ArgParser:
    p = ArgParser(prog=PROG,
                  description="Train the MaterialGAN generator (StyleGAN2, 9-channel SVBRDF maps).",
                  epilog="Multi-GPU / multi-node: launch with torchrun; --batch is the total over "
                         "all processes.")
    p.add_argument("--data", metavar="SPEC",
                   help="procedural | DIR (folders of maps) | deschaintre:DIR (5-tile PNGs) | "
                        "mix:SPEC,SPEC (required unless resuming)")
    p.add_argument("--config", choices=sorted(CONFIGS), help="network and training preset "
                   "(default small; on resume: the checkpoint's, which must match when given)")
    p.add_argument("--outdir", metavar="DIR", default="training-runs",
                   help="parent folder of the run folders (default %(default)s)")
    p.add_argument("--resume", metavar="PATH|auto", help="continue from a checkpoint, or 'auto'")
    p.add_argument("--padding", choices=PADDINGS, help="the generator's padding: zeros (the "
                   "paper's; default) or circular (maps that tile, no rim at the edges). On resume "
                   "the checkpoint's; another one only when starting a new run from a checkpoint "
                   "outside a run folder (fine-tuning a model with circular padding)")
    p.add_argument("--batch", type=_positive_int, help="total batch over all processes")
    p.add_argument("--kimg", type=_positive_float, help="train until this many thousand images")
    p.add_argument("--lr", type=_positive_float, help="Adam learning rate of G and D")
    p.add_argument("--gamma", type=_nonneg_float, help="R1 weight gamma")
    p.add_argument("--precision", choices=PRECISIONS, help="fp32 or bf16 autocast of the main phases")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                   help="channels_last memory format")
    p.add_argument("--seed", type=int, help="seed of weights, latents, noise and data")
    p.add_argument("--tick-kimg", type=_positive_float, help="status line every N kimg")
    p.add_argument("--snapshot-kimg", type=_positive_float, help="checkpoint every N kimg")
    p.add_argument("--sample-kimg", type=_positive_float, help="sample grid every N kimg")
    p.add_argument("--workers", type=int, help="data-loading processes per rank (0: in the "
                   "training process; default 1 on the CPU, up to 8 per GPU on CUDA)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    p.add_argument("--dry-run", action="store_true", help="check the inputs, print the options, exit")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    return p


# ---------------------------------------------------------------------------------------------


_RUN_RE = re.compile(r"^(\d{5})-")


def find_auto_resume(outdir: Path) -> Path | None:
    """``OUTDIR/latest.pt``, else ``latest.pt`` of the highest-numbered run under OUTDIR."""
    if (outdir / "latest.pt").is_file():
        return outdir / "latest.pt"
    if not outdir.is_dir():
        return None
    runs = []
    for d in outdir.iterdir():
        m = _RUN_RE.match(d.name)
        if m and d.is_dir() and (d / "latest.pt").is_file():
            runs.append((int(m.group(1)), d.name, d))
    return max(runs)[2] / "latest.pt" if runs else None


def next_run_dir(outdir: Path, desc: str) -> Path:
    """``OUTDIR/NNNNN-desc`` with NNNNN one above the highest existing run number."""
    ids = [int(m.group(1)) for d in (outdir.iterdir() if outdir.is_dir() else [])
           if (m := _RUN_RE.match(d.name))]
    return outdir / f"{max(ids, default=-1) + 1:05d}-{desc}"


def _is_run_dir(d: Path) -> bool:
    return (d / "training_options.json").is_file()


@dataclass
class RunSetup:
    """What a run trains, settled from the options and the checkpoint to resume (validated
    before anything is written)."""

    ckpt_path: Path | None                 # the checkpoint resumed, or None for a fresh run
    ckpt: dict | None
    config_name: str
    G_cfg: GeneratorConfig
    D_cfg: DiscriminatorConfig
    T: TrainConfig                         # with the options given on the command line
    data_spec: str


def resolve_setup(args: argparse.Namespace) -> RunSetup:
    """The checkpoint to resume (``--resume PATH|auto``), the networks, the training
    configuration with the command line's overrides, and the dataset."""
    ckpt_path: Path | None = None
    if args.resume == "auto":
        ckpt_path = find_auto_resume(Path(args.outdir))
        if ckpt_path is None:
            log.info("--resume auto: no latest.pt under %s; starting a new run", args.outdir)
    elif args.resume:
        ckpt_path = Path(args.resume)
    ck = load_checkpoint(ckpt_path) if ckpt_path is not None else None

    if ck is not None:
        G_cfg, D_cfg = ck["G_config"], ck["D_config"]
        if D_cfg is None or ck.get("D") is None:
            raise CheckpointError(f"{ckpt_path}: holds no discriminator (an inference-only or imported "
                                  f"checkpoint cannot be resumed)")
        opts_old = ck.get("training_options") or {}
        if args.padding is not None and args.padding != G_cfg.padding:
            if _is_run_dir(ckpt_path.resolve().parent):
                raise MganError(f"--padding {args.padding}: {ckpt_path} continues a run trained "
                                f"with {G_cfg.padding} padding; to fine-tune with another padding, "
                                f"start a new run from a copy of the checkpoint outside the run "
                                f"folder")
            log.info("fine-tuning %s (%s padding) with %s padding", ckpt_path, G_cfg.padding,
                     args.padding)
            G_cfg = dataclasses.replace(G_cfg, padding=args.padding)
        if args.config is not None:
            want_G, want_D, _ = CONFIGS[args.config]
            if not (want_G.same_weights(G_cfg) and want_D == D_cfg):
                raise CheckpointError(f"{ckpt_path}: a checkpoint of another architecture than "
                                      f"--config {args.config} (generator {G_cfg.summary()}, "
                                      f"expected {want_G.summary()})")
        config_name = args.config or opts_old.get("config") or "custom"
        try:
            T = TrainConfig.from_dict(opts_old["train_config"]) if "train_config" in opts_old \
                else CONFIGS.get(config_name, CONFIGS["small"])[2]
        except (TypeError, ValueError, MganError) as e:
            raise CheckpointError(f"{ckpt_path}: bad training options: {e}") from None
        data_spec = args.data or opts_old.get("data")
        if not data_spec:
            raise MganError("--data is required (the checkpoint does not name its dataset)")
    else:
        config_name = args.config or "small"
        G_cfg, D_cfg, T = CONFIGS[config_name]
        if args.padding is not None:
            G_cfg = dataclasses.replace(G_cfg, padding=args.padding)
        data_spec = args.data
        if not data_spec:
            raise MganError("--data is required: procedural, DIR, deschaintre:DIR or mix:A,B")

    overrides = {k: v for k, v in {
        "batch": args.batch, "kimg": args.kimg, "lr_g": args.lr, "lr_d": args.lr,
        "r1_gamma": args.gamma, "precision": args.precision, "channels_last": args.channels_last,
        "seed": args.seed, "tick_kimg": args.tick_kimg, "snapshot_kimg": args.snapshot_kimg,
        "sample_kimg": args.sample_kimg}.items() if v is not None}
    if ck is not None and "batch" in overrides and overrides["batch"] != T.batch:
        log.warning("--batch %d differs from the checkpoint's %d: the resumed run is not the "
                    "continuation of the uninterrupted one", overrides["batch"], T.batch)
    T = dataclasses.replace(T, **overrides)
    return RunSetup(ckpt_path, ck, config_name, G_cfg, D_cfg, T, data_spec)


def run_folder(args: argparse.Namespace, setup: RunSetup) -> tuple[Path, str]:
    """``(run folder, how it is taken)``: the run folder of the checkpoint resumed, else the
    next ``OUTDIR/NNNNN-CONFIG-DATA``; checked (see mgan_runtime.outputs)."""
    ckpt_path = setup.ckpt_path
    if setup.ckpt is not None and _is_run_dir(ckpt_path.resolve().parent):
        run_dir = ckpt_path.resolve().parent
        return run_dir, check_target(run_dir, PROG, resume=True, what="run folder",
                                     legacy=lambda d: files_under(d) if _is_run_dir(d) else None)
    run_dir = next_run_dir(Path(args.outdir),
                           f"{setup.config_name}-{dataset_name(setup.data_spec)}")
    return run_dir, check_target(run_dir, PROG, what="run folder")


class _TqdmHandler(logging.Handler):
    def __init__(self, bar):
        super().__init__()
        self.bar = bar

    def emit(self, record):
        try:
            self.bar.write(self.format(record), file=sys.stderr)
        except Exception:  # pragma: no cover - never let logging kill training
            self.handleError(record)


class TrainProgress:
    """While training: SIGINT / SIGTERM ask to stop after the current step (a second one
    aborts at once), and with ``show`` a kimg bar on stderr with the log lines above it."""

    def __init__(self, show: bool, total_kimg: float, start_kimg: float):
        self.show, self.total_kimg, self.start_kimg = show, total_kimg, start_kimg
        self.signal = 0                    # the signal that asked to stop, 0 if none
        self.bar = None
        self._old_signals: dict = {}
        self._saved_handlers: list = []

    def __enter__(self) -> TrainProgress:
        self._old_signals = {s: signal.signal(s, self._on_signal)
                             for s in (signal.SIGINT, signal.SIGTERM)}
        if self.show:
            self.bar = tqdm(total=round(self.total_kimg, 3), initial=round(self.start_kimg, 3),
                            unit="kimg", dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} kimg "
                            "[{elapsed}<{remaining}]{postfix}")
            handler = _TqdmHandler(self.bar)
            handler.setFormatter(logging.Formatter("%(message)s"))
            root = logging.getLogger()
            root.handlers, self._saved_handlers = [handler], root.handlers
        return self

    def __exit__(self, *exc) -> bool:
        for s, h in self._old_signals.items():
            signal.signal(s, h)
        if self.bar is not None:
            self.bar.close()
            logging.getLogger().handlers = self._saved_handlers
        return False

    def _on_signal(self, signum, _frame):
        if self.signal:
            raise KeyboardInterrupt
        self.signal = signum
        log.warning("signal %d: stopping after this step (again to abort now)", signum)

    def stopping(self) -> bool:
        return bool(self.signal)

    def update(self, cur_nimg, total_nimg, stats) -> None:
        if self.bar is not None:
            if stats is not None:
                self.bar.set_postfix_str(f"G {_f(stats.get('loss/G'))} D "
                                         f"{_f(stats.get('loss/D'))} "
                                         f"{stats['imgs_per_s']:.2f} img/s", refresh=False)
            self.bar.update(round(cur_nimg / 1000 - self.bar.n, 6))  # redraws every 0.1 s at most


def train_command(args: argparse.Namespace) -> int:
    """Run ``mgan-train``: settle the run, check its folder, train, stop cleanly."""
    if args.workers is not None and args.workers < 0:
        raise MganError(f"--workers: expected an integer >= 0, found {args.workers}")
    setup_logging(args.verbose, args.quiet)
    log.info("allocator: %s", retain_freed_memory())   # reuse freed activations, no page faults
    log.info("subnormal floats flushed to zero: %s", flush_denormals())
    setup = resolve_setup(args)
    T = setup.T

    # -- devices, data ---------------------------------------------------------------------
    info, device = init_distributed(args.device)
    workers = args.workers if args.workers is not None else _default_workers(device)
    dataset = open_dataset(setup.data_spec, setup.G_cfg.resolution, T.seed)
    trainer = Trainer(setup.G_cfg, setup.D_cfg, T, device=device, dist_info=info)
    if setup.ckpt is not None:
        trainer.load_checkpoint(setup.ckpt, str(setup.ckpt_path))
    run_dir, run_mode = run_folder(args, setup)
    options = {
        "config": setup.config_name,
        "G_config": setup.G_cfg.to_dict(),
        "D_config": setup.D_cfg.to_dict(),
        "train_config": T.to_dict(),
        "data": setup.data_spec,
        "data_name": dataset_name(setup.data_spec),
        "run_dir": str(run_dir),
        "resume": None if setup.ckpt_path is None else str(setup.ckpt_path),
        "resume_kimg": trainer.cur_nimg / 1000,
        "world_size": info.world_size,
        "batch_per_process": trainer.batch_per_rank,
        "device": str(device),
        "workers": workers,
        "torch_version": _torch_version(),
    }
    history = (setup.ckpt or {}).get("training_options") or {}
    if "widened_from" in history:                 # a grown model keeps where it came from
        options["widened_from"] = history["widened_from"]
    if args.dry_run:
        if info.is_main:
            print(json.dumps(options, indent=2))
        return 0
    if info.is_main:
        begin_incomplete(run_dir, PROG, run_mode)   # .incomplete until training stops cleanly
        write_json(run_dir / "training_options.json", options)
        log.info("run folder %s", run_dir)

    show = info.is_main and sys.stderr.isatty() and not args.quiet
    try:
        with TrainProgress(show, T.kimg, trainer.cur_nimg / 1000) as progress:
            result = trainer.train(dataset, run_dir, training_options=options, workers=workers,
                                   progress_fn=progress.update, abort_fn=progress.stopping)
    finally:
        if info.distributed and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if info.is_main:
        finish_incomplete(run_dir, PROG)   # latest.pt holds where it stopped
    if info.is_main and not args.quiet:
        what = "stopped" if result.aborted else "done"
        print(f"{PROG}: {what} at kimg {result.kimg:.3f} in {run_dir}"
              + (f"; checkpoint {result.checkpoint}" if result.checkpoint else ""), file=sys.stderr)
    return 128 + progress.signal if result.aborted else 0


def _default_workers(device) -> int:
    if device.type != "cuda":
        return 1
    per_node = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    return max(1, min(8, (os.cpu_count() or 2) // per_node - 1))


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _torch_version() -> str:
    return str(torch.__version__)  # TorchVersion (a str subclass) would not load weights_only


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mgan-train``; returns the exit status (0; 2 on bad input; 128+signal
    when stopped by SIGINT/SIGTERM after writing ``latest.pt``)."""
    args = parse_cli(build_parser(), argv)
    if isinstance(args, int):
        return args
    return run_cli(PROG, lambda: train_command(args))


if __name__ == "__main__":
    sys.exit(main())
