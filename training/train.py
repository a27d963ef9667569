"""StyleGAN2 training of the SVBRDF generator, as the MaterialGAN paper used it.

Losses (Karras et al. 2020, "Analyzing and improving the image quality of StyleGAN"):

* G: non-saturating logistic loss ``softplus(-D(G(z)))``;
* D: logistic loss ``softplus(D(G(z))) + softplus(-D(x))``;
* lazy R1 on reals every ``r1_interval`` steps: ``gamma/2 · |∇ₓD(x)|²``, scaled by the interval;
* lazy path-length regularization every ``pl_interval`` steps on ``batch / pl_batch_shrink``
  samples: ``pl_weight · (|Jᵀy| - a)²`` with ``y ~ N(0, 1/(H·W))``, ``|Jᵀy|`` the per-sample
  norm of the gradient of ``sum(G(w)·y)`` with respect to W+ (squared sum over w_dim, mean over
  rows, square root) and ``a`` its running mean (decay ``pl_decay``), scaled by the interval;
* style mixing: each sample takes, with probability ``style_mixing_prob``, the W+ rows from a
  random crossover row on from a second latent;
* Adam(0, 0.99) with the lazy-regularization correction of the paper (lr and betas raised to
  ``interval / (interval + 1)``); an EMA copy ``G_ema`` with a half-life of ``ema_kimg``
  thousand images (optionally ramped up over the first images as in StyleGAN2-ADA).

Every random draw of a step comes from a generator seeded with ``(seed, rank, step, phase)``
and every training image from ``(seed, global image index)``: the state needed for an exact
resume is the step counter, the optimizer states, the networks and the path-length mean, all
of which are in the checkpoint (its ``training_state`` entry). A resumed run with the same
batch and world size continues bit for bit on the CPU.

Distributed training (``torchrun``): every rank holds a full copy of the networks, computes
its share of the batch and all-reduces the gradients (one flat buffer per phase) before each
optimizer step, as StyleGAN2-ADA does; the path-length mean and ``w_avg`` are updated from
all-reduced batch means so that the ranks stay identical. Only rank 0 writes files.

Outputs in the run folder: ``training_options.json``, ``stats.jsonl`` (one JSON line per
tick), ``reals.png`` and ``samples-{kimg:06d}.png`` (maps and flash renders of fixed latents),
``network-snapshot-{kimg:06d}.pt`` (``{kimg:06d}.{rest:03d}`` between whole kimg: see
:func:`kimg_tag`) and ``latest.pt`` (written atomically). At the end the
checkpoint also holds the two initial latents of the paper (:func:`compute_initial_latents`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import resource
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mgan_runtime.capture import PREVIEW_IMAGE_SIZE
from mgan_runtime.errors import CheckpointError, DataError, MganError, ModelError

from . import checkpoint as ckpt_io
from .device import PRECISIONS
from .latents import compute_initial_latents, embed_latent, low_roughness_maps, mean_latent
from .networks import (
    Discriminator,
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
    config_from_dict,
)
from .render import render_flash

log = logging.getLogger(__name__)

# the initial latents moved to .latents; their old names here
embed_maps = embed_latent
low_roughness_target = low_roughness_maps

# Phase ids of the counter-based random streams.
_PHASE_G_MAIN, _PHASE_G_REG, _PHASE_D_MAIN, _STREAM_SAMPLES = 0, 1, 2, 3
TRAINING_STATE_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Configs


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of a training run (StyleGAN2 config F defaults, as the paper used).

    ``batch`` is the total over all processes. The R1 weight: StyleGAN2 used gamma 10 at
    1024² (FFHQ); the 256² configs of StyleGAN2-ADA use gamma 1 ("paper256") and its heuristic
    ``0.0002·R²/batch`` gives 0.4 at 256²/32. We take gamma = 1 for all presets.
    """

    batch: int = 32                        # total minibatch over all ranks (config F: 32)
    kimg: float = 25000.0                  # length of training, thousands of real images shown
    lr_g: float = 0.002                    # generator Adam lr (config F: 0.002; paper range 0.001-0.0025)
    lr_d: float = 0.002                    # discriminator Adam lr
    betas: tuple[float, float] = (0.0, 0.99)  # Adam betas of both networks
    adam_eps: float = 1e-8                 # Adam epsilon
    r1_gamma: float = 1.0                  # R1 weight gamma (0 disables); see the class docstring
    r1_interval: int = 16                  # lazy R1: every N steps, scaled by N
    pl_weight: float = 2.0                 # path-length weight (0 disables)
    pl_interval: int = 4                   # lazy path-length: every N steps, scaled by N
    pl_decay: float = 0.01                 # decay of the running path-length mean
    pl_batch_shrink: int = 2               # path-length batch = per-rank batch // this
    style_mixing_prob: float = 0.9         # probability that a sample mixes two latents
    ema_kimg: float = 10.0                 # G_ema half-life in kimg (config F: 10 at batch 32)
    ema_rampup: float | None = None        # half-life <= cur_nimg · rampup early on (None: off)
    tick_kimg: float = 4.0                 # status line and stats.jsonl row every N kimg
    snapshot_kimg: float = 200.0           # network-snapshot + latest.pt every N kimg
    sample_kimg: float = 50.0              # samples-*.png every N kimg
    num_samples: int = 8                   # rows of the sample grids (fixed latents)
    seed: int = 0                          # seed of weights, latents, noise and data
    precision: str = "fp32"                # "fp32" or "bf16" autocast of the main phases (R1 and
                                           # path length, double backward, stay fp32)
    channels_last: bool = False            # channels_last memory format for nets and inputs
    fused_modconv: bool = False            # grouped-conv modulation; the unfused form is faster
                                           # to train on CPU (and is what StyleGAN2-ADA trains)
    latent_steps: int = 300                # Adam steps of the low-roughness embedding at the end

    def __post_init__(self):
        def bad(name, expected):
            raise MganError(f"TrainConfig.{name}: expected {expected}, found {getattr(self, name)!r}")

        for name in ("batch", "r1_interval", "pl_interval", "pl_batch_shrink", "num_samples"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "an integer >= 1")
        for name in ("kimg", "lr_g", "lr_d", "tick_kimg", "snapshot_kimg", "sample_kimg", "ema_kimg"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                bad(name, "a number > 0")
        for name in ("r1_gamma", "pl_weight"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                bad(name, "a number >= 0")
        for name in ("pl_decay", "style_mixing_prob"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0 <= v <= 1:
                bad(name, "a number in [0, 1]")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad("betas", "two numbers in [0, 1)")
        if self.ema_rampup is not None and not self.ema_rampup > 0:
            bad("ema_rampup", "None or a number > 0")
        if self.precision not in PRECISIONS:
            bad("precision", f"one of {', '.join(PRECISIONS)}")
        if not isinstance(self.latent_steps, int) or self.latent_steps < 0:
            bad("latent_steps", "an integer >= 0")

    def to_dict(self) -> dict:
        """Plain-types dict (lists for tuples) for JSON and checkpoints."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`MganError`."""
        return config_from_dict(cls, d, MganError)


# Presets: (GeneratorConfig, DiscriminatorConfig, TrainConfig).
#
# "paper": the authors' network (StyleGAN2 config F at 256², 9 channels, 30 M parameters in G);
#   batch 32, lr 0.002, gamma 1, EMA 10 kimg (the 256² recipe of StyleGAN2; MaterialGAN trained
#   its generator with the official StyleGAN2 code).
# "small": same 256² output, 14 W+ rows and 13 noise inputs (so fitting, export and rendering
#   treat it exactly like the paper model), but z_dim = w_dim = 128, 4 mapping layers and
#   channels min(2048 / r, 64) (8 at 256², 16 at 128², 32 at 64², 64 below): 0.5 M parameters in
#   G, 0.4 M in D. channels_last measured 1.4x faster here (bf16 another 1.1x, left off);
#   about 3.7 images/s on one core of this (busy) 2-core machine (bench/train.py), i.e.
#   roughly 25 kimg in 2 hours. lr 0.0025 and EMA 2.5 kimg (= 10 · 8/32) with ramp-up.
# "tiny": 32², for tests and smoke runs (seconds per kimg).
CONFIGS: dict[str, tuple[GeneratorConfig, DiscriminatorConfig, TrainConfig]] = {
    "paper": (
        GeneratorConfig(),
        DiscriminatorConfig(),
        TrainConfig(),
    ),
    "small": (
        GeneratorConfig(z_dim=128, w_dim=128, mapping_layers=4, fmaps_base=2048, fmaps_max=64),
        DiscriminatorConfig(fmaps_base=2048, fmaps_max=64),
        TrainConfig(batch=8, kimg=1000.0, lr_g=0.0025, lr_d=0.0025, ema_kimg=2.5, ema_rampup=0.05,
                    tick_kimg=0.5, snapshot_kimg=2.0, sample_kimg=2.0, channels_last=True,
                    latent_steps=200),
    ),
    "tiny": (
        GeneratorConfig(resolution=32, z_dim=32, w_dim=32, mapping_layers=2, fmaps_base=512,
                        fmaps_max=32),
        DiscriminatorConfig(resolution=32, fmaps_base=512, fmaps_max=32),
        TrainConfig(batch=4, kimg=0.2, lr_g=0.0025, lr_d=0.0025, ema_kimg=0.1, ema_rampup=0.05,
                    tick_kimg=0.04, snapshot_kimg=0.08, sample_kimg=0.08, num_samples=4,
                    latent_steps=50),
    ),
}


# ---------------------------------------------------------------------------------------------
# Pure building blocks (losses, regularizers, mixing, EMA)


def g_loss_nonsat(fake_logits: torch.Tensor) -> torch.Tensor:
    """Non-saturating generator loss ``mean(softplus(-D(G(z))))``.

    Args:
        fake_logits: ``[N, 1]`` discriminator logits of generated maps.

    Returns:
        Scalar loss.
    """
    return F.softplus(-fake_logits.float()).mean()


def d_loss_logistic(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """Logistic discriminator loss ``mean(softplus(D(fake))) + mean(softplus(-D(real)))``.

    Args:
        real_logits: ``[N, 1]`` logits of real maps.
        fake_logits: ``[M, 1]`` logits of generated maps.

    Returns:
        Scalar loss.
    """
    return F.softplus(fake_logits.float()).mean() + F.softplus(-real_logits.float()).mean()


def r1_penalty(D: Callable[[torch.Tensor], torch.Tensor], real: torch.Tensor) -> torch.Tensor:
    """R1 gradient penalty per sample, ``|∇ₓ sum D(x)|²`` (without the gamma/2 factor).

    The graph is kept (``create_graph=True``) so that the penalty can be back-propagated into
    the discriminator's parameters.

    Args:
        D: the discriminator, ``[N, C, H, W] -> [N, 1]``.
        real: ``[N, C, H, W]`` real maps (detached here).

    Returns:
        ``[N]`` squared gradient norms.
    """
    x = real.detach().requires_grad_(True)
    logits = D(x)
    (grad,) = torch.autograd.grad(logits.float().sum(), x, create_graph=True)
    return grad.square().sum(dim=tuple(range(1, grad.ndim)))


def path_lengths(images: torch.Tensor, w_plus: torch.Tensor, pl_noise: torch.Tensor) -> torch.Tensor:
    """Per-sample Jacobian-vector norm of path-length regularization.

    ``g = ∂ sum(images · pl_noise) / ∂ w_plus``; the length is ``sqrt(mean_rows(sum_w g²))``.
    The graph is kept so that the penalty can be back-propagated.

    Args:
        images: ``[N, C, H, W]`` generator output computed from ``w_plus``.
        w_plus: ``[N, num_ws, w_dim]`` the W+ input (part of the graph of ``images``).
        pl_noise: ``[N, C, H, W]`` random directions, usually ``randn / sqrt(H·W)``.

    Returns:
        ``[N]`` lengths.
    """
    (grad,) = torch.autograd.grad((images.float() * pl_noise).sum(), w_plus, create_graph=True)
    return grad.square().sum(dim=2).mean(dim=1).sqrt()


def path_length_penalty(
    lengths: torch.Tensor,
    pl_mean: torch.Tensor,
    decay: float,
    batch_mean: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Path-length penalty and the updated running mean.

    ``a' = a + decay · (mean(lengths) - a)``; penalty ``(lengths - a')²``.

    Args:
        lengths: ``[N]`` from :func:`path_lengths`.
        pl_mean: ``[]`` running mean ``a`` (0 before the first update).
        decay: the lerp factor (0.01).
        batch_mean: ``[]`` mean length to use instead of ``mean(lengths)`` (the all-reduced mean
            over the ranks in distributed training).

    Returns:
        ``(penalty [N], new_mean [])``; ``new_mean`` is detached.
    """
    m = lengths.detach().mean() if batch_mean is None else batch_mean.detach()
    new_mean = pl_mean.detach().to(m.dtype).lerp(m, decay)
    return (lengths - new_mean).square(), new_mean


def style_mix(w_a: torch.Tensor, w_b: torch.Tensor, cutoff: torch.Tensor | int) -> torch.Tensor:
    """Style mixing: rows ``< cutoff`` from ``w_a``, rows ``>= cutoff`` from ``w_b``.

    Args:
        w_a: ``[N, num_ws, w_dim]`` first latents (broadcast W).
        w_b: ``[N, num_ws, w_dim]`` second latents.
        cutoff: crossover row per sample ``[N]`` (int64) or one int; ``num_ws`` means no mixing.

    Returns:
        ``[N, num_ws, w_dim]``.
    """
    num_ws = w_a.shape[1]
    cut = torch.as_tensor(cutoff, device=w_a.device).reshape(-1, 1, 1)
    rows = torch.arange(num_ws, device=w_a.device).reshape(1, -1, 1) < cut  # [N or 1, num_ws, 1]
    return torch.where(rows, w_a, w_b)


def mixing_cutoffs(n: int, num_ws: int, prob: float, generator: torch.Generator | None = None,
                   device: torch.device | str = "cpu") -> torch.Tensor:
    """Random crossover rows: with probability ``prob`` uniform in [1, num_ws - 1], else num_ws.

    Returns:
        int64 ``[n]``.
    """
    mix = torch.rand(n, generator=generator, device=device) < prob
    cut = torch.randint(1, max(num_ws, 2), (n,), generator=generator, device=device)
    return torch.where(mix & (num_ws > 1), cut, torch.full_like(cut, num_ws))


def ema_beta(batch: int, ema_kimg: float, cur_nimg: int, ema_rampup: float | None = None) -> float:
    """Per-step EMA decay ``0.5 ** (batch / ema_nimg)``, half-life ``ema_kimg`` thousand images.

    With ``ema_rampup`` the half-life is at most ``cur_nimg · ema_rampup`` (StyleGAN2-ADA).
    """
    ema_nimg = ema_kimg * 1000.0
    if ema_rampup is not None:
        ema_nimg = min(ema_nimg, cur_nimg * ema_rampup)
    return 0.5 ** (batch / max(ema_nimg, 1e-8))


@torch.no_grad()
def ema_update(G_ema: nn.Module, G: nn.Module, beta: float) -> None:
    """``p_ema <- beta · p_ema + (1 - beta) · p`` for every parameter; buffers are copied.

    Args:
        G_ema: the EMA copy (updated in place).
        G: the trained network (same architecture).
        beta: decay in [0, 1].
    """
    for (name_e, p_e), (name, p) in zip(G_ema.named_parameters(), G.named_parameters()):
        if name_e != name:
            raise ModelError(f"ema_update: parameter {name_e!r} of G_ema does not match {name!r} of G")
        p_e.copy_(p.detach().lerp(p_e, beta))
    for b_e, b in zip(G_ema.buffers(), G.buffers()):
        b_e.copy_(b)


def lazy_adam_params(lr: float, betas: Sequence[float], interval: int) -> tuple[float, tuple[float, float]]:
    """Adam lr and betas corrected for lazy regularization every ``interval`` steps.

    ``ratio = interval / (interval + 1)``; returns ``(lr · ratio, (b1 ** ratio, b2 ** ratio))``.
    """
    ratio = interval / (interval + 1)
    return lr * ratio, (betas[0] ** ratio, betas[1] ** ratio)


# ---------------------------------------------------------------------------------------------
# Random streams


def _seed_of(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1, np.uint64)[0])


def torch_rng(device: torch.device | str, *keys: int) -> torch.Generator:
    """A torch.Generator on ``device`` seeded from a tuple of non-negative ints (counter-based)."""
    g = torch.Generator(device=device)
    g.manual_seed(_seed_of(*keys))
    return g


# ---------------------------------------------------------------------------------------------
# Distributed


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in a (possibly single-process) run."""

    rank: int = 0                          # global rank
    world_size: int = 1                    # number of processes
    local_rank: int = 0                    # rank on this node (CUDA device index)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str | None = None) -> tuple[DistInfo, torch.device]:
    """Join the ``torchrun`` process group when launched by it (``WORLD_SIZE`` > 1).

    Backend: NCCL on CUDA, gloo on the CPU. Without torchrun's environment nothing is
    initialized and a single-process :class:`DistInfo` is returned.

    Args:
        device: "cpu", "cuda" or None (CUDA when available).

    Returns:
        ``(DistInfo, torch.device)``; on CUDA the device is ``cuda:LOCAL_RANK``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise MganError("device cuda: no CUDA device is available")
    dev = torch.device("cuda", local % max(torch.cuda.device_count(), 1)) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1:
        import torch.distributed as dist
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo",
                                    device_id=dev if use_cuda else None)
        log.info("rank %d/%d (local %d) on %s, backend %s", rank, world, local, dev,
                 dist.get_backend())
    return DistInfo(rank=rank, world_size=world, local_rank=local), dev


def _all_reduce_mean(t: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.distributed:
        import torch.distributed as dist
        dist.all_reduce(t)
        t /= info.world_size
    return t


def _broadcast_module(module: nn.Module, info: DistInfo) -> None:
    if not info.distributed:
        return
    import torch.distributed as dist
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def module_fingerprint(module: nn.Module) -> torch.Tensor:
    """float64 ``[2]``: sum and sum of squares of all parameters and buffers (a sync check)."""
    with torch.no_grad():
        ts = [t.detach().double() for t in list(module.parameters()) + list(module.buffers())]
        s = sum(t.sum() for t in ts)
        q = sum(t.square().sum() for t in ts)
    return torch.stack([torch.as_tensor(s), torch.as_tensor(q)]).cpu()


def check_consistency(modules: Mapping[str, nn.Module], info: DistInfo, device) -> None:
    """Raise ``RuntimeError`` if any module differs from rank 0's (bitwise fingerprint)."""
    if not info.distributed:
        return
    import torch.distributed as dist
    for name, m in modules.items():
        fp = module_fingerprint(m).to(device)
        ref = fp.clone()
        dist.broadcast(ref, src=0)
        if not torch.equal(fp, ref):
            raise RuntimeError(f"rank {info.rank}: {name} diverged from rank 0 "
                               f"({fp.tolist()} vs {ref.tolist()})")


# ---------------------------------------------------------------------------------------------
# Data (a thin adapter over mgan_training.data)


def open_dataset(spec: str, resolution: int, seed: int = 0):
    """Open a dataset of :mod:`mgan_training.data` from its command-line spec.

    Args:
        spec: ``procedural``, a folder ``DIR`` (:class:`~mgan_training.data.MapFolderDataset`),
            ``deschaintre:DIR`` (5-tile PNGs) or ``mix:SPEC,SPEC,...`` of those (equal weights).
        resolution: training resolution R.
        seed: data seed (item ``i`` is a pure function of ``(seed, i)``).

    Returns:
        A dataset: ``dataset[i] -> float32 [9, R, R]``, ``dataset.resolution``.

    Raises:
        DataError: unknown spec, missing or empty folder, unreadable or mismatched materials.
    """
    from . import data as D
    spec = str(spec).strip()
    try:
        if not spec:
            raise DataError("dataset: empty spec")
        if spec.startswith("mix:"):
            parts = [p.strip() for p in spec[4:].split(",") if p.strip()]
            if not parts:
                raise DataError("dataset mix: expected mix:SPEC,SPEC (for example mix:procedural,DIR)")
            return D.MixedDataset([open_dataset(p, resolution, seed + 1 + i) for i, p in enumerate(parts)],
                                  seed=seed)
        if spec == "procedural":
            return D.ProceduralDataset(resolution, seed)
        if spec.startswith("deschaintre:"):
            return D.DeschaintreDataset(spec[len("deschaintre:"):], resolution, seed)
        if not Path(spec).is_dir():
            raise DataError(f"dataset {spec}: not 'procedural', 'deschaintre:DIR', 'mix:A,B' or an "
                            f"existing folder")
        return D.MapFolderDataset(spec, resolution, seed)
    except ValueError as e:  # bad resolution or weights
        raise DataError(f"dataset {spec}: {e}") from None


def dataset_name(spec: str) -> str:
    """Short name of a dataset spec for run folders: ``procedural``, ``DIRNAME``, ``mix-...``."""
    spec = str(spec).strip()
    if spec.startswith("mix:"):
        return "mix-" + "-".join(dataset_name(p) for p in spec[4:].split(",") if p.strip())
    if spec.startswith("deschaintre:"):
        return "deschaintre-" + (Path(spec[len("deschaintre:"):]).resolve().name or "data")
    if spec == "procedural":
        return spec
    name = Path(spec).resolve().name or "data"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def batch_iterator(dataset, batch_total: int, info: DistInfo, start_step: int = 0, workers: int = 0,
                   pin_memory: bool = False):
    """Endless iterator over this rank's real batches ``[B, 9, R, R]`` from step ``start_step``.

    Batch ``k`` of rank ``r`` holds items ``(k · world + r) · B + b``
    (:class:`mgan_training.data.BatchDataset`), so the stream does not depend on the workers
    and a resumed run reads what the uninterrupted one would have.
    """
    from . import data as D
    if batch_total % info.world_size:
        raise MganError(f"batch {batch_total} is not divisible by the {info.world_size} processes")
    per_rank = batch_total // info.world_size
    chunk = 1 << 20
    k = int(start_step)
    while True:
        loader = D.make_loader(dataset, per_rank, rank=info.rank, world_size=info.world_size,
                               start_batch=k, num_batches=chunk, num_workers=workers,
                               pin_memory=pin_memory)
        yield from loader
        k += chunk


# ---------------------------------------------------------------------------------------------
# Sample sheets


SAMPLE_VIEWS = ((0.0, 0.0, 16.0), (-3.0, 3.0, 16.0))  # collocated flash positions, cm
SAMPLE_IMAGE_SIZE = PREVIEW_IMAGE_SIZE               # material width, cm (the authors' captures)
SAMPLE_LIGHT_POWER = 1500.0


def map_sheet(maps: np.ndarray | torch.Tensor, image_size: float = SAMPLE_IMAGE_SIZE,
              views: Sequence[Sequence[float]] = SAMPLE_VIEWS,
              light_power: float = SAMPLE_LIGHT_POWER) -> np.ndarray:
    """One row per material: albedo, normal, roughness, specular, then one flash render per view.

    Args:
        maps: ``[N, 9, R, R]`` in [-1, 1] (unclamped generator output is fine).
        image_size: material width in cm.
        views: collocated camera/flash positions (cm).
        light_power: flash intensity.

    Returns:
        float32 ``[3, H, W]`` in [0, 1].
    """
    from mgan_runtime.mapio import tex_strip
    from mgan_runtime.preview import image_grid
    t = torch.as_tensor(maps).detach().float().cpu()
    pos = torch.tensor(views, dtype=torch.float32)
    rows = []
    for m in t:
        strip = tex_strip(m.numpy())  # [3, R, 4R]
        r = m.shape[-1]
        tiles = [strip[:, :, k * r:(k + 1) * r] for k in range(4)]
        with torch.no_grad():
            renders = render_flash(m[None], pos, pos, light_power, image_size)  # [V, 3, R, R]
        rows.append(tiles + [x for x in renders.numpy()])
    return image_grid(rows, pad=max(1, r // 64), fill=1.0)


# ---------------------------------------------------------------------------------------------
# Trainer


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


@dataclass(frozen=True)
class TrainResult:
    """What :meth:`Trainer.train` did."""

    run_dir: str | None                    # folder written (None without one)
    cur_nimg: int                          # images shown at the end
    kimg: float                            # cur_nimg / 1000
    steps: int                             # steps done in total (all sessions)
    aborted: bool                          # stopped by abort_fn before kimg was reached
    checkpoint: str | None                 # last checkpoint written
    seconds: float                         # training time of this session


class Trainer:
    """StyleGAN2 training state and step.

    Holds ``G``, ``G_ema``, ``D``, their optimizers, the path-length mean and the counters.
    :meth:`step` runs one iteration (G main, G path-length when due, D main, D R1 when due, EMA)
    on a real batch; :meth:`train` runs the loop with ticks, files and checkpoints.

    Args:
        G_config, D_config: architectures (resolutions and channels must agree).
        config: :class:`TrainConfig`.
        device: torch device.
        dist_info: this process's place in a distributed run.
    """

    def __init__(self, G_config: GeneratorConfig, D_config: DiscriminatorConfig,
                 config: TrainConfig, device: torch.device | str = "cpu",
                 dist_info: DistInfo = DistInfo()):
        if G_config.resolution != D_config.resolution or G_config.img_channels != D_config.img_channels:
            raise ModelError(f"G makes {G_config.img_channels}x{G_config.resolution}² maps but D reads "
                             f"{D_config.img_channels}x{D_config.resolution}²")
        self.config = config
        self.dist = dist_info
        self.device = torch.device(device)
        if config.batch % dist_info.world_size:
            raise MganError(f"batch {config.batch} is not divisible by the "
                            f"{dist_info.world_size} processes")
        self.batch_per_rank = config.batch // dist_info.world_size
        g = min(D_config.mbstd_group_size, self.batch_per_rank)
        if self.batch_per_rank % g:
            raise MganError(f"the per-process batch {self.batch_per_rank} is not divisible by the "
                            f"minibatch-std group size {g}")
        self.pl_batch = max(1, self.batch_per_rank // config.pl_batch_shrink)
        # Same weights on every rank: the init draws from the seed (and rank 0 broadcasts).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_seed_of(config.seed, 101))
            self.G = Generator(G_config)
            self.D = Discriminator(D_config)
            self.G_ema = Generator(G_config)
        self.G.to(self.device).train()
        self.D.to(self.device).train()
        self.G_ema.to(self.device).eval().requires_grad_(False)
        self.G_ema.load_state_dict(self.G.state_dict())
        if config.channels_last:
            for m in (self.G, self.D, self.G_ema):
                m.to(memory_format=torch.channels_last)
        lr_g, betas_g = lazy_adam_params(config.lr_g, config.betas, config.pl_interval)
        lr_d, betas_d = lazy_adam_params(config.lr_d, config.betas, config.r1_interval)
        self.G_opt = torch.optim.Adam(self.G.parameters(), lr=lr_g, betas=betas_g, eps=config.adam_eps)
        self.D_opt = torch.optim.Adam(self.D.parameters(), lr=lr_d, betas=betas_d, eps=config.adam_eps)
        self.pl_mean = torch.zeros([], device=self.device)
        self.cur_nimg = 0
        self.batch_idx = 0
        self.cur_tick = 0
        self.train_seconds = 0.0
        _broadcast_module(self.G, dist_info)
        _broadcast_module(self.D, dist_info)
        _broadcast_module(self.G_ema, dist_info)

    # -- state ----------------------------------------------------------------------------

    def training_state(self) -> dict:
        """Counters and running values for an exact resume (plain types)."""
        return {
            "version": TRAINING_STATE_VERSION,
            "cur_nimg": int(self.cur_nimg),
            "batch_idx": int(self.batch_idx),
            "cur_tick": int(self.cur_tick),
            "pl_mean": self.pl_mean.detach().float().cpu().reshape([]),
            "train_seconds": float(self.train_seconds),
            "seed": int(self.config.seed),
            "batch": int(self.config.batch),
            "world_size": int(self.dist.world_size),
        }

    def checkpoint(self, training_options: Mapping | None = None, latents: Mapping | None = None) -> dict:
        """The checkpoint dict (``mgan_training.checkpoint`` format plus ``training_state``)."""
        ck = ckpt_io.build_checkpoint(
            G=self.G, G_ema=self.G_ema, D=self.D, G_opt=self.G_opt, D_opt=self.D_opt,
            kimg=self.cur_nimg / 1000.0, training_options=dict(training_options or {}),
            latents=latents if latents is not None
            else {"mean": mean_latent(self.G_ema, samples=0).to_dict()})
        ck["training_state"] = self.training_state()
        return ck

    def load_checkpoint(self, ck: Mapping, source: str = "checkpoint") -> None:
        """Restore networks, optimizers and counters from a :func:`checkpoint.load_checkpoint` dict.

        Raises:
            CheckpointError: another architecture, no discriminator or optimizer states.
        """
        if ck["G_config"] != self.G.config:
            raise CheckpointError(f"{source}: the checkpoint's generator ({_arch(ck['G_config'])}) is of "
                                  f"another architecture than the requested one ({_arch(self.G.config)})")
        if ck.get("D_config") != self.D.config or ck.get("D") is None:
            raise CheckpointError(f"{source}: holds no discriminator of the requested architecture "
                                  f"(an inference-only or foreign checkpoint cannot be resumed)")
        if ck.get("G") is None or ck.get("G_ema") is None:
            raise CheckpointError(f"{source}: holds no G/G_ema weights")
        self.G.load_state_dict(ck["G"], strict=True)
        self.G_ema.load_state_dict(ck["G_ema"], strict=True)
        self.D.load_state_dict(ck["D"], strict=True)
        try:
            if ck.get("G_opt") is not None:
                self.G_opt.load_state_dict(ck["G_opt"])
            if ck.get("D_opt") is not None:
                self.D_opt.load_state_dict(ck["D_opt"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise CheckpointError(f"{source}: optimizer state does not fit the networks: {e}") from None
        if ck.get("G_opt") is None or ck.get("D_opt") is None:
            log.warning("%s: no optimizer state; Adam starts afresh", source)
        # Adam keeps the lr in its state dict: use the configured (possibly changed) one.
        lr_g, betas_g = lazy_adam_params(self.config.lr_g, self.config.betas, self.config.pl_interval)
        lr_d, betas_d = lazy_adam_params(self.config.lr_d, self.config.betas, self.config.r1_interval)
        for opt, lr, betas in ((self.G_opt, lr_g, betas_g), (self.D_opt, lr_d, betas_d)):
            for gr in opt.param_groups:
                gr["lr"], gr["betas"] = lr, betas
        st = ck.get("training_state")
        if isinstance(st, Mapping):
            self.cur_nimg = int(st.get("cur_nimg", round(ck.get("kimg", 0.0) * 1000)))
            self.batch_idx = int(st.get("batch_idx", 0))
            self.cur_tick = int(st.get("cur_tick", 0))
            self.train_seconds = float(st.get("train_seconds", 0.0))
            pl = st.get("pl_mean")
            pl = torch.as_tensor(0.0 if pl is None else pl, dtype=torch.float32)
            self.pl_mean = pl.to(self.device).reshape([])
            if int(st.get("batch", self.config.batch)) != self.config.batch or \
                    int(st.get("world_size", self.dist.world_size)) != self.dist.world_size:
                log.warning("%s: resumed with another batch or process count: the data stream "
                            "and random draws differ from an uninterrupted run", source)
        else:
            self.cur_nimg = int(round(float(ck.get("kimg", 0.0)) * 1000))
            log.warning("%s: no training_state; continuing from kimg %.1f with fresh counters",
                        source, self.cur_nimg / 1000)
        if self.config.channels_last:
            for m in (self.G, self.D, self.G_ema):
                m.to(memory_format=torch.channels_last)

    # -- step -----------------------------------------------------------------------------

    def _autocast(self):
        if self.config.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device, torch.float32, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.config.channels_last else x

    def _draw(self, phase: int, n: int) -> dict:
        g = torch_rng(self.device, self.config.seed, self.dist.rank, self.batch_idx, phase)
        cfg = self.G.config
        z = torch.randn(n, cfg.z_dim, generator=g, device=self.device)
        z2 = torch.randn(n, cfg.z_dim, generator=g, device=self.device)
        cutoff = mixing_cutoffs(n, cfg.num_ws, self.config.style_mixing_prob, g, self.device)
        noise = self.G.make_noise(n, "random", generator=g, device=self.device)
        return {"z": z, "z2": z2, "cutoff": cutoff, "noise": noise, "generator": g}

    def run_G(self, draw: dict, G: Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mapping (with style mixing) and synthesis of a draw.

        Returns:
            ``(maps [N, 9, R, R], w_plus [N, num_ws, w_dim], w [N, w_dim] of the first latents)``.
        """
        G = self.G if G is None else G
        num_ws = G.config.num_ws
        w = G.mapping(draw["z"])  # [N, w_dim]
        w_plus = w[:, None, :].repeat(1, num_ws, 1)
        if self.config.style_mixing_prob > 0:  # no .any() test: it would sync a GPU every call
            w2 = G.mapping(draw["z2"])[:, None, :].expand(-1, num_ws, -1)
            w_plus = style_mix(w_plus, w2, draw["cutoff"])
        maps = G.synthesis(w_plus, draw["noise"], fused_modconv=self.config.fused_modconv)
        if self.config.channels_last:
            maps = maps.contiguous(memory_format=torch.channels_last)
        return maps, w_plus, w

    def _sync_grads(self, module: nn.Module) -> None:
        params = [p for p in module.parameters() if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if self.dist.distributed and params:
            import torch.distributed as dist
            flat = torch.cat([p.grad.flatten() for p in params])
            dist.all_reduce(flat)
            flat /= self.dist.world_size
            off = 0
            for p in params:
                n = p.numel()
                p.grad.copy_(flat[off:off + n].view_as(p.grad))
                off += n
        for p in params:
            torch.nan_to_num(p.grad, nan=0.0, posinf=1e5, neginf=-1e5, out=p.grad)

    def _g_main(self) -> dict:
        self.G.requires_grad_(True)
        self.D.requires_grad_(False)
        draw = self._draw(_PHASE_G_MAIN, self.batch_per_rank)
        with self._autocast():
            maps, _, w = self.run_G(draw)
            logits = self.D(maps)
        loss = g_loss_nonsat(logits)
        self.G_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.G)
        self.G_opt.step()
        w_mean = _all_reduce_mean(w.detach().float().mean(dim=0, keepdim=True), self.dist)
        self.G.update_w_avg(w_mean)
        return {"loss/G": loss.detach(), "scores/fake": logits.detach().float().mean()}

    def _g_reg(self) -> dict:
        self.G.requires_grad_(True)
        self.D.requires_grad_(False)
        draw = self._draw(_PHASE_G_REG, self.pl_batch)
        maps, w_plus, _ = self.run_G(draw)
        h, w = maps.shape[-2:]
        pl_noise = torch.randn(maps.shape, generator=draw["generator"], device=self.device) / math.sqrt(h * w)
        lengths = path_lengths(maps, w_plus, pl_noise)
        batch_mean = _all_reduce_mean(lengths.detach().mean().clone(), self.dist)
        penalty, self.pl_mean = path_length_penalty(lengths, self.pl_mean, self.config.pl_decay, batch_mean)
        loss = penalty.mean() * (self.config.pl_weight * self.config.pl_interval)
        self.G_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.G)
        self.G_opt.step()
        return {"loss/pl_penalty": penalty.detach().mean(), "pl_mean": self.pl_mean.clone()}

    def _d_main(self, real: torch.Tensor) -> dict:
        self.G.requires_grad_(False)
        self.D.requires_grad_(True)
        draw = self._draw(_PHASE_D_MAIN, self.batch_per_rank)
        with self._autocast():
            with torch.no_grad():
                fake, _, _ = self.run_G(draw)
            fake_logits = self.D(fake.detach())
            real_logits = self.D(real)
        loss = d_loss_logistic(real_logits, fake_logits)
        self.D_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.D)
        self.D_opt.step()
        return {"loss/D": loss.detach(), "scores/real": real_logits.detach().float().mean()}

    def _d_reg(self, real: torch.Tensor) -> dict:
        self.G.requires_grad_(False)
        self.D.requires_grad_(True)
        r1 = r1_penalty(self.D, real)
        loss = r1.mean() * (self.config.r1_gamma / 2 * self.config.r1_interval)
        self.D_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.D)
        self.D_opt.step()
        return {"loss/r1_penalty": r1.detach().mean()}

    def step(self, real: torch.Tensor) -> dict:
        """One training iteration on this rank's real batch.

        Phases: G main; G path-length (every ``pl_interval`` steps); D main; D R1 (every
        ``r1_interval`` steps); EMA update; counters.

        Args:
            real: ``[batch_per_rank, 9, R, R]`` real maps in [-1, 1].

        Returns:
            Statistics of this step as 0-d detached tensors (this rank's values; no device sync).
        """
        cfg = self.config
        real = self._prep(real)
        stats = self._g_main()
        if cfg.pl_weight > 0 and self.batch_idx % cfg.pl_interval == 0:
            stats.update(self._g_reg())
        stats.update(self._d_main(real))
        if cfg.r1_gamma > 0 and self.batch_idx % cfg.r1_interval == 0:
            stats.update(self._d_reg(real))
        self.G.requires_grad_(False)
        self.D.requires_grad_(False)
        beta = ema_beta(cfg.batch, cfg.ema_kimg, self.cur_nimg, cfg.ema_rampup)
        ema_update(self.G_ema, self.G, beta)
        self.cur_nimg += cfg.batch
        self.batch_idx += 1
        return stats

    PHASES = ("G_main", "G_pl", "D_main", "D_r1")

    def run_phase(self, name: str, real: torch.Tensor | None = None) -> dict:
        """Run one phase of :meth:`step` alone (benchmarks, tests): G_main, G_pl, D_main, D_r1.

        The optimizer steps, but the EMA and the counters do not move.

        Args:
            name: one of :attr:`PHASES`.
            real: ``[batch_per_rank, 9, R, R]`` real maps (the D phases).

        Returns:
            The phase's statistics.
        """
        if name == "G_main":
            out = self._g_main()
        elif name == "G_pl":
            out = self._g_reg()
        elif name in ("D_main", "D_r1"):
            if real is None:
                raise MganError(f"phase {name} needs a real batch")
            real = self._prep(real)
            out = self._d_main(real) if name == "D_main" else self._d_reg(real)
        else:
            raise MganError(f"unknown phase {name!r}; expected one of {', '.join(self.PHASES)}")
        self.G.requires_grad_(False)
        self.D.requires_grad_(False)
        return out

    # -- samples and files ----------------------------------------------------------------

    def sample_latents(self) -> dict:
        """Fixed latents of the sample grids: z ``[S, z_dim]`` and noise, from the seed."""
        g = torch_rng("cpu", self.config.seed, _STREAM_SAMPLES)
        cfg = self.G.config
        z = torch.randn(self.config.num_samples, cfg.z_dim, generator=g)
        noise = make_noise_cpu(cfg, self.config.num_samples, g)
        return {"z": z, "noise": noise}

    @torch.no_grad()
    def samples(self, latents: dict | None = None) -> torch.Tensor:
        """G_ema maps of the fixed sample latents, ``[S, 9, R, R]`` on the CPU."""
        lat = self.sample_latents() if latents is None else latents
        out = []
        for i in range(lat["z"].shape[0]):
            z = lat["z"][i:i + 1].to(self.device)
            noise = [n[i:i + 1].to(self.device) for n in lat["noise"]]
            out.append(self.G_ema(z, noise).float().cpu())
        return torch.cat(out)

    def train(
        self,
        dataset,
        run_dir: str | os.PathLike | None,
        *,
        training_options: Mapping | None = None,
        workers: int = 0,
        progress_fn: Callable[[int, int, dict | None], None] | None = None,
        abort_fn: Callable[[], bool] | None = None,
        final_latents: bool = True,
    ) -> TrainResult:
        """Train until ``config.kimg`` thousand images (or ``abort_fn()``), writing the run folder.

        Args:
            dataset: real materials, ``dataset[i] -> [9, R, R]`` (:func:`open_dataset`).
            run_dir: output folder (rank 0 writes; None: no files at all).
            training_options: stored in each checkpoint (and ``training_options.json`` by the CLI).
            workers: data-loading worker processes per rank (0: in the main process).
            progress_fn: called after every step as ``(cur_nimg, total_nimg, None)`` and at every
                tick as ``(cur_nimg, total_nimg, stats_dict)``.
            abort_fn: polled every step; True stops after the step with a final snapshot
                (``latest.pt``) so that ``--resume`` continues.
            final_latents: at the end (not on abort), compute and store the initial latents.

        Returns:
            :class:`TrainResult`.
        """
        cfg = self.config
        res = getattr(dataset, "resolution", None)
        if res != self.G.config.resolution:
            raise DataError(f"the dataset gives {res}² maps but the generator makes "
                            f"{self.G.config.resolution}²")
        total_nimg = int(round(cfg.kimg * 1000))
        main = self.dist.is_main
        out = Path(run_dir) if (run_dir is not None and main) else None
        opts = dict(training_options or {})
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            _truncate_stats(out / "stats.jsonl", self.cur_nimg)
        sample_lat = self.sample_latents()
        last_ckpt = None
        session_start = time.perf_counter()
        t_prev = session_start
        seconds_before = self.train_seconds
        data = batch_iterator(dataset, cfg.batch, self.dist, self.batch_idx, workers,
                              pin_memory=self.device.type == "cuda")
        if out is not None and self.cur_nimg == 0:
            reals = torch.from_numpy(np.stack([dataset[i] for i in range(cfg.num_samples)]))
            _write_sheet(out / "reals.png", reals)
            _write_sheet(out / f"samples-{0:06d}.png", self.samples(sample_lat))
        tick_start_nimg = self.cur_nimg
        acc: dict[str, list[torch.Tensor]] = {}
        aborted = False
        stop_local = False
        log.info("training from kimg %.3f to %.3f, batch %d (%d per process x %d), %s on %s",
                 self.cur_nimg / 1000, total_nimg / 1000, cfg.batch, self.batch_per_rank,
                 self.dist.world_size, cfg.precision, self.device)
        while self.cur_nimg < total_nimg:
            real = next(data)
            for k, v in self.step(real).items():
                acc.setdefault(k, []).append(v)
            stop_local = stop_local or (bool(abort_fn()) if abort_fn is not None else False)
            at_tick = self.cur_nimg >= min(tick_start_nimg + cfg.tick_kimg * 1000, total_nimg)
            stop = stop_local
            if self.dist.distributed:
                # All ranks must stop at the same step: agree every 16 steps and at ticks (an
                # all-reduce per step would stall a GPU pipeline).
                stop = False
                if at_tick or self.batch_idx % 16 == 0:
                    import torch.distributed as dist
                    flag = torch.tensor([1.0 if stop_local else 0.0], device=self.device)
                    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                    stop = bool(flag.item() > 0)
            aborted = stop and self.cur_nimg < total_nimg
            done = self.cur_nimg >= total_nimg or aborted
            if progress_fn is not None:
                progress_fn(self.cur_nimg, total_nimg, None)
            if not done and not at_tick:
                continue
            # -- tick --
            now = time.perf_counter()
            tick_time = now - t_prev
            self.train_seconds = seconds_before + (now - session_start)
            stats = self._tick_stats(acc, tick_time, self.cur_nimg - tick_start_nimg)
            acc = {}
            t_prev = now
            prev_nimg, tick_start_nimg = tick_start_nimg, self.cur_nimg
            if out is not None:
                _append_jsonl(out / "stats.jsonl", stats)
            log.info(_status_line(stats))
            if progress_fn is not None:
                progress_fn(self.cur_nimg, total_nimg, stats)
            self.cur_tick += 1
            snap = _crossed(prev_nimg, self.cur_nimg, cfg.snapshot_kimg) or done
            if _crossed(prev_nimg, self.cur_nimg, cfg.sample_kimg) or done:
                if out is not None:
                    _write_sheet(out / f"samples-{kimg_tag(self.cur_nimg)}.png", self.samples(sample_lat))
            if snap:
                check_consistency({"G": self.G, "D": self.D, "G_ema": self.G_ema}, self.dist, self.device)
                latents = None
                if done and not aborted and final_latents and out is not None:
                    latents = compute_initial_latents(self.G_ema, steps=cfg.latent_steps, device=self.device)
                if out is not None:
                    last_ckpt = self._write_snapshot(out, opts, latents)
            t_prev = time.perf_counter() if snap else t_prev  # exclude file time from the next tick
            if done:
                break
        return TrainResult(run_dir=str(out) if out is not None else None, cur_nimg=self.cur_nimg,
                           kimg=self.cur_nimg / 1000, steps=self.batch_idx, aborted=aborted,
                           checkpoint=None if last_ckpt is None else str(last_ckpt),
                           seconds=time.perf_counter() - session_start)

    def _tick_stats(self, acc: dict, tick_time: float, tick_nimg: int) -> dict:
        keys = sorted(acc)
        rows = [torch.stack([torch.stack([torch.as_tensor(x, device=self.device).double().reshape([])
                                          for x in acc[k]]).sum(),
                             torch.tensor(float(len(acc[k])), dtype=torch.float64, device=self.device)])
                for k in keys]
        vals = torch.stack(rows) if rows else torch.zeros(1, 2, dtype=torch.float64, device=self.device)
        if self.dist.distributed:
            import torch.distributed as dist
            dist.all_reduce(vals)
        vals = vals.cpu()
        stats: dict[str, Any] = {
            "tick": self.cur_tick,
            "kimg": round(self.cur_nimg / 1000, 4),
            "cur_nimg": self.cur_nimg,
            "steps": self.batch_idx,
            "time": round(self.train_seconds, 2),
            "sec_per_tick": round(tick_time, 3),
            "sec_per_kimg": round(tick_time / max(tick_nimg, 1) * 1000, 3),
            "imgs_per_s": round(tick_nimg / max(tick_time, 1e-9), 3),
        }
        for i, k in enumerate(keys):
            s, n = vals[i].tolist()
            stats[k] = s / n if n else None
        stats["lr_g"] = self.G_opt.param_groups[0]["lr"]
        stats["lr_d"] = self.D_opt.param_groups[0]["lr"]
        stats["ema_beta"] = ema_beta(self.config.batch, self.config.ema_kimg, self.cur_nimg,
                                     self.config.ema_rampup)
        stats["mem_cpu_peak_gb"] = round(_peak_rss_gb(), 3)
        if self.device.type == "cuda":
            stats["mem_gpu_peak_gb"] = round(torch.cuda.max_memory_allocated(self.device) / 2**30, 3)
            torch.cuda.reset_peak_memory_stats(self.device)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in stats.items()}

    def _write_snapshot(self, out: Path, opts: Mapping, latents: Mapping | None) -> Path:
        ck = self.checkpoint(opts, latents)
        path = out / f"network-snapshot-{kimg_tag(self.cur_nimg)}.pt"
        ckpt_io.write_checkpoint(path, ck)
        latest = out / "latest.pt"
        tmp = out / f".latest.pt.{os.getpid()}.tmp"
        try:  # a hard link costs nothing; the rename keeps latest.pt whole at every moment
            if tmp.exists():
                tmp.unlink()
            os.link(path, tmp)
            os.replace(tmp, latest)
        except OSError:
            if tmp.exists():
                tmp.unlink()
            ckpt_io.write_checkpoint(latest, ck)
        return path


def make_noise_cpu(config: GeneratorConfig, n: int, generator: torch.Generator) -> list[torch.Tensor]:
    """``num_layers`` noise tensors ``[n, 1, r, r]`` from a CPU generator."""
    return [torch.randn((n,) + s[1:], generator=generator) for s in config.noise_shapes]


def _arch(cfg: GeneratorConfig) -> str:
    return (f"{cfg.resolution}², w_dim {cfg.w_dim}, z_dim {cfg.z_dim}, {cfg.mapping_layers} mapping layers, "
            f"fmaps {cfg.fmaps_base}/{cfg.fmaps_max}")


def kimg_tag(cur_nimg: int) -> str:
    """The kimg in snapshot and sample file names: ``000012`` at whole kimg, ``000000.080`` in
    between (images are counted one by one, so three decimals are exact and names unique)."""
    whole, rest = divmod(int(cur_nimg), 1000)
    return f"{whole:06d}" if rest == 0 else f"{whole:06d}.{rest:03d}"


def snapshot_kimg(path: str | os.PathLike) -> float | None:
    """The kimg of a ``network-snapshot-<tag>.pt`` name (:func:`kimg_tag`), else None."""
    name = Path(path).name
    if not (name.startswith("network-snapshot-") and name.endswith(".pt")):
        return None
    try:
        return float(name[len("network-snapshot-"):-3])
    except ValueError:
        return None


def _crossed(prev_nimg: int, cur_nimg: int, every_kimg: float) -> bool:
    every = every_kimg * 1000.0
    return math.floor(cur_nimg / every) > math.floor(prev_nimg / every)


def _write_sheet(path: Path, maps: torch.Tensor) -> None:
    from mgan_runtime.fileio import write_image
    write_image(path, map_sheet(maps))


def _append_jsonl(path: Path, row: Mapping) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _truncate_stats(path: Path, cur_nimg: int) -> None:
    """On resume, drop the stats rows written after the checkpoint (atomic rewrite)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if int(json.loads(line).get("cur_nimg", 0)) <= cur_nimg:
                keep.append(line)
        except (ValueError, AttributeError):
            continue  # a line cut by a kill
    from mgan_runtime.fileio import write_text
    write_text(path, "".join(k + "\n" for k in keep))


def _status_line(s: Mapping) -> str:
    def f(k, fmt):
        v = s.get(k)
        return "-" if v is None else format(v, fmt)
    parts = [f"tick {s['tick']:<4d}", f"kimg {s['kimg']:<9.3f}", f"time {_fmt_time(s['time'])}",
             f"sec/kimg {s['sec_per_kimg']:.1f}", f"img/s {s['imgs_per_s']:.2f}",
             f"G {f('loss/G', '.3f')}", f"D {f('loss/D', '.3f')}",
             f"r1 {f('loss/r1_penalty', '.4f')}", f"pl {f('pl_mean', '.4f')}",
             f"mem {s.get('mem_gpu_peak_gb', s['mem_cpu_peak_gb']):.2f}GB"]
    return "  ".join(parts)


def _fmt_time(sec: float) -> str:
    sec = int(sec)
    if sec < 60:
        return f"{sec}s"
    if sec < 3600:
        return f"{sec // 60}m{sec % 60:02d}s"
    return f"{sec // 3600}h{sec // 60 % 60:02d}m"
