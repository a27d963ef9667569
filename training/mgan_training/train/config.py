"""Training configuration: TrainConfig, its presets and the training-state version."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

from mgan_runtime.errors import MganError

from ..device import PRECISIONS
from ..networks import (
    DiscriminatorConfig,
    GeneratorConfig,
    config_from_dict,
)

TRAINING_STATE_VERSION = 1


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
# "small-wide": "small" with twice the channels at 16² and below (fmaps_max 128): more capacity
#   where the structure of a material is decided, at little extra cost per image (the 256²-32²
#   layers are unchanged); the wider config of the equal-CPU-time comparison in the model card.
# "small-hires": "small" with twice the channels from 64² up (min(4096 / r, 64): 16 at 256²,
#   32 at 128², 64 at 64² and below): the capacity of the fine detail, where the real-capture
#   benchmark finds the default model lacking (the normal map of its embeddings of the authors'
#   maps accounts for most of their error at the photos).
# "tiny": 32², for tests and smoke runs (seconds per kimg).
_SMALL_TRAIN = TrainConfig(batch=8, kimg=1000.0, lr_g=0.0025, lr_d=0.0025, ema_kimg=2.5,
                           ema_rampup=0.05, tick_kimg=0.5, snapshot_kimg=2.0, sample_kimg=2.0,
                           channels_last=True, latent_steps=200)
CONFIGS: dict[str, tuple[GeneratorConfig, DiscriminatorConfig, TrainConfig]] = {
    "paper": (
        GeneratorConfig(),
        DiscriminatorConfig(),
        TrainConfig(),
    ),
    "small": (
        GeneratorConfig(z_dim=128, w_dim=128, mapping_layers=4, fmaps_base=2048, fmaps_max=64),
        DiscriminatorConfig(fmaps_base=2048, fmaps_max=64),
        _SMALL_TRAIN,
    ),
    "small-wide": (
        GeneratorConfig(z_dim=128, w_dim=128, mapping_layers=4, fmaps_base=2048, fmaps_max=128),
        DiscriminatorConfig(fmaps_base=2048, fmaps_max=128),
        _SMALL_TRAIN,
    ),
    "small-hires": (
        GeneratorConfig(z_dim=128, w_dim=128, mapping_layers=4, fmaps_base=4096, fmaps_max=64),
        DiscriminatorConfig(fmaps_base=4096, fmaps_max=64),
        _SMALL_TRAIN,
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
