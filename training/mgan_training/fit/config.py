"""The fit's configurations, views and result records, with their validation."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mgan_runtime.capture import Capture
from mgan_runtime.errors import MganError
from mgan_runtime.maps import PAPER_CLAMPS, Clamps

from ..device import (
    PRECISIONS,
)
from ..latents import LatentCode
from ..render import FlashGeometry, flash_geometry

STRATEGIES = {1: "W+ only", 2: "W+ and noise jointly", 3: "alternate W+ and noise"}


OPTIMIZERS = ("adam", "sign")


INITS = ("auto", "mean", "low_roughness")


LATENT_SPACES = ("w", "w+", "w+n")



Callback = Callable[[int, dict], Any]


def _positive_int(name, v, minimum=1):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < minimum:
        raise MganError(f"{name} must be an integer >= {minimum}, found {v!r}")


def _check_common(cfg, name):
    if cfg.precision not in PRECISIONS:
        raise MganError(f"{name}.precision must be one of {PRECISIONS}, found {cfg.precision!r}")
    if not isinstance(cfg.clamps, Clamps):
        raise MganError(f"{name}.clamps must be a mgan_runtime.maps.Clamps")
    lo, hi = cfg.clamps.bounds()
    if np.any(lo >= hi) or np.any(lo < -1) or np.any(hi > 1):
        raise MganError(f"{name}.clamps: each range must be increasing inside [-1, 1], found "
                        f"{cfg.clamps.to_dict()}")


def _check_loss_weights(where: str, pixel: float, feature: float | None) -> None:
    """Finite, >= 0, and not both zero (nothing would be optimized)."""
    for name, v in (("pixel_weight", pixel), ("feature_weight", feature)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise MganError(f"{where}.{name} must be a finite number >= 0, found {v!r}")
    if pixel == 0 and feature == 0:
        raise MganError(f"{where}: pixel_weight and feature_weight are both 0: nothing to "
                        f"optimize")


def map_factors(what: str, value) -> tuple[float, float, float, float]:
    """``value`` as four finite factors >= 0, one per map (albedo, normal, roughness,
    specular), or :class:`MganError` naming ``what``."""
    w = tuple(value) if isinstance(value, (tuple, list)) else ()
    if len(w) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0
                              for v in w):
        raise MganError(f"{what} must be four finite numbers >= 0 (albedo, normal, roughness, "
                        f"specular), such as 100,0,100,100; found {value!r}")
    return tuple(float(v) for v in w)


def _check_coverage(where: str, weight: float, sigma: float) -> None:
    if not (math.isfinite(weight) and weight >= 0):
        raise MganError(f"{where}.coverage_weight must be a finite number >= 0, found {weight!r}")
    if not (math.isfinite(sigma) and sigma > 0):
        raise MganError(f"{where}.coverage_sigma must be a finite number > 0, found {sigma!r}")


def _check_layer_weights(name, w):
    if len(w) != 4 or not all(math.isfinite(float(x)) and float(x) >= 0 for x in w):
        raise MganError(f"{name} must be 4 non-negative numbers, found {list(w)}")


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_latent`. The defaults are the paper's, with the fixes above."""

    iterations: int = 2000                 # total iterations, the two-start warm-up included
                                           # (the paper's count; mgan-fit and FitOptions
                                           # pass LATENT_ITERATIONS)
    strategy: int = 3                      # 1: W+ only; 2: W+ and noise together; 3: alternate
    latent_steps: int = 10                 # strategy 3: W+ iterations per cycle
    noise_steps: int = 10                  # strategy 3: noise iterations per cycle
    lr: float = 0.02                       # learning rate of W+ and noise (the paper)
    optimizer: str = "adam"                # "adam" (persistent) or "sign" (authors' re-created Adam)
    betas: tuple[float, float] = (0.9, 0.999)  # Adam betas (the sign step does not use them)
    eps: float = 1e-8                      # Adam epsilon
    pixel_weight: float = 1.0              # lambda1, weight of the gamma-space pixel MSE
    feature_weight: float | None = None    # lambda2; None: the extractor's default (vgg.py)
    feature_views: int = 0                 # 0: feature loss on every view (exact, the default);
                                           # K: on K views per iteration, in turn (opt-in, cheaper)
    coverage_weight: float = 0.0           # weight of loss.coverage_prior on the generator's maps
                                           # (0: off, the paper's objective)
    coverage_sigma: float = 0.1            # half-vector angle (radians) of loss.highlight_coverage
    noise_weight: float = 0.0              # weight of loss.noise_regularization of the noise
                                           # inputs (0: off, the paper's objective)
    latent_layer_weights: tuple[float, ...] = (1 / 14, 1 / 14, 4 / 14, 8 / 14)  # W+ phase
    noise_layer_weights: tuple[float, ...] = (8 / 19, 8 / 19, 2 / 19, 1 / 19)   # noise phase
    joint_layer_weights: tuple[float, ...] = (0.125, 0.125, 0.125, 0.125)      # strategy 2
    clamps: Clamps = PAPER_CLAMPS      # value ranges after the generator (roughness clamp)
    init: str = "auto"                     # "auto" (both starts, keep the better), "mean", "low_roughness"
    select_iterations: int = 80            # warm-up iterations of the two starts ("auto")
    select_window: int = 20                # iterations averaged by the start selection
    batch_starts: bool | None = None       # two starts as one batch; None: on CUDA only (faster
                                           # there; on the CPU row by row was measured faster)
    precision: str = "fp32"                # "fp32" or "bf16" (generator and features in bf16)
    fused_modconv: bool = False            # generator's grouped-conv modulation (False: unfused)
    channels_last: bool = True             # channels_last generator and feature network (faster on CPU)
    seed: int = 0                          # seed of everything random (mean-w estimate)

    def __post_init__(self):
        _positive_int("FitConfig.iterations", self.iterations, 0)
        if self.strategy not in STRATEGIES:
            raise MganError(f"FitConfig.strategy must be 1, 2 or 3, found {self.strategy!r}")
        _positive_int("FitConfig.latent_steps", self.latent_steps)
        _positive_int("FitConfig.noise_steps", self.noise_steps)
        _positive_int("FitConfig.select_iterations", self.select_iterations)
        _positive_int("FitConfig.select_window", self.select_window)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise MganError(f"FitConfig.lr must be > 0, found {self.lr!r}")
        if self.optimizer not in OPTIMIZERS:
            raise MganError(f"FitConfig.optimizer must be one of {OPTIMIZERS}, found {self.optimizer!r}")
        if self.init not in INITS:
            raise MganError(f"FitConfig.init must be one of {INITS}, found {self.init!r}")
        _check_loss_weights("FitConfig", self.pixel_weight, self.feature_weight)
        _positive_int("FitConfig.feature_views", self.feature_views, 0)
        _check_coverage("FitConfig", self.coverage_weight, self.coverage_sigma)
        if not (math.isfinite(self.noise_weight) and self.noise_weight >= 0):
            raise MganError(f"FitConfig.noise_weight must be a finite number >= 0, found "
                            f"{self.noise_weight!r}")
        for name in ("latent_layer_weights", "noise_layer_weights", "joint_layer_weights"):
            _check_layer_weights(f"FitConfig.{name}", getattr(self, name))
        _check_common(self, "FitConfig")

    def to_dict(self) -> dict:
        """Plain-types dict (reports, resume checks)."""
        d = dataclasses.asdict(self)
        d["clamps"] = self.clamps.to_dict()
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


@dataclass(frozen=True)
class EmbedConfig:
    """Settings of :func:`embed_maps` (fitting a latent to known maps)."""

    iterations: int = 300                  # iterations per latent space
    spaces: tuple[str, ...] = ("w", "w+", "w+n")  # chained: each starts from the previous result
    lr: float = 0.02                       # Adam learning rate
    optimizer: str = "adam"                # "adam" or "sign"
    strategy: int = 3                      # W+N space: 2 joint or 3 alternate (1 = W+ only)
    latent_steps: int = 10                 # strategy 3 cycle
    noise_steps: int = 10
    clamps: Clamps = PAPER_CLAMPS      # clamps applied to the generator output
    precision: str = "fp32"                # "fp32" or "bf16" generator
    fused_modconv: bool = False            # generator modulation
    channels_last: bool = True             # channels_last generator copy (faster on CPU)
    seed: int = 0                          # seed (mean-w estimate of an untrained generator)

    def __post_init__(self):
        _positive_int("EmbedConfig.iterations", self.iterations, 0)
        bad = [s for s in self.spaces if s not in LATENT_SPACES]
        if not self.spaces or bad:
            raise MganError(f"EmbedConfig.spaces must be a non-empty subset of {LATENT_SPACES} "
                            f"in that order, found {list(self.spaces)}")
        if self.optimizer not in OPTIMIZERS:
            raise MganError(f"EmbedConfig.optimizer must be one of {OPTIMIZERS}")
        if self.strategy not in STRATEGIES:
            raise MganError(f"EmbedConfig.strategy must be 1, 2 or 3, found {self.strategy!r}")
        _check_common(self, "EmbedConfig")


@dataclass(frozen=True)
class PixelFitConfig:
    """Settings of :func:`fit_pixels` (per-pixel baseline, post-refinement, higher resolution)."""

    iterations: int = 2000                 # Adam iterations
    lr: float = 0.01                       # learning rate (the newer official code)
    betas: tuple[float, float] = (0.9, 0.999)  # Adam betas
    pixel_weight: float = 1.0              # lambda1
    feature_weight: float | None = None    # lambda2; None: extractor default; 0: pixel loss only
    layer_weights: tuple[float, ...] = (0.125, 0.125, 0.125, 0.125)  # feature layer weights
    clamps: Clamps = PAPER_CLAMPS      # the maps are projected into these after each step
    init: str = "random"                   # start without init maps: "random" or "const"
    precision: str = "fp32"                # "fp32" or "bf16" feature network
    channels_last: bool = True             # channels_last feature network
    seed: int = 0                          # seed of the random start
    # refinement controls (all off by default: the plain per-pixel fit)
    prior_weight: float = 0.0              # weight of mean((maps - start)²): stay near the start
    prior_map_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
                                           # that prior's factor per map (albedo, normal,
                                           # roughness, specular): 0 frees a map
    residual_scale: int = 1                # >1: optimize start + upsampled residual this much coarser
    validation_every: int = 10             # with validation views: their pixel MSE every N iterations
    patience: int = 0                      # with validation views: stop after N iterations without
                                           # a better validation MSE (0: run all iterations;
                                           # checked at the validation iterations only)
    coverage_weight: float = 0.0           # weight of loss.coverage_prior (0: off)
    coverage_sigma: float = 0.1            # half-vector angle (radians) of loss.highlight_coverage
    coverage_groups: int = 0               # >1: the coverage prior's mean per group of pixels of
                                           # like albedo (loss.albedo_groups of the start maps)
    seam_weight: float = 0.0               # weight of the wrap-around steps (last column to
                                           # first, last row to first), squared, summed and
                                           # divided by the pixel count: maps that tile (0: off)

    def __post_init__(self):
        _positive_int("PixelFitConfig.iterations", self.iterations, 0)
        _positive_int("PixelFitConfig.coverage_groups", self.coverage_groups, 0)
        if not (math.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise MganError(f"PixelFitConfig.prior_weight must be a finite number >= 0, found "
                            f"{self.prior_weight!r}")
        object.__setattr__(self, "prior_map_weights", map_factors(
            "PixelFitConfig.prior_map_weights", self.prior_map_weights))
        _check_coverage("PixelFitConfig", self.coverage_weight, self.coverage_sigma)
        if not (math.isfinite(self.seam_weight) and self.seam_weight >= 0):
            raise MganError(f"PixelFitConfig.seam_weight must be a finite number >= 0, found "
                            f"{self.seam_weight!r}")
        _positive_int("PixelFitConfig.residual_scale", self.residual_scale)
        _positive_int("PixelFitConfig.validation_every", self.validation_every)
        _positive_int("PixelFitConfig.patience", self.patience, 0)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise MganError(f"PixelFitConfig.lr must be > 0, found {self.lr!r}")
        if self.init not in ("random", "const"):
            raise MganError(f"PixelFitConfig.init must be 'random' or 'const', found {self.init!r}")
        _check_loss_weights("PixelFitConfig", self.pixel_weight, self.feature_weight)
        _check_layer_weights("PixelFitConfig.layer_weights", self.layer_weights)
        _check_common(self, "PixelFitConfig")


# The iterations of mgan-fit's latent fit (the two starts' warm-up included) and of its
# per-pixel fit (``--prior none``). The paper's latent fit runs 2000; on the 31 real captures of
# bench/fit_real.py the pipeline at 300 renders the views the fit did not see better (0.95x
# their error as a geometric mean) in about a quarter of the time: after a few hundred iterations the
# latent starts drawing highlights where only the fitted views have them
# (docs/benchmarks.md, "The latent fit's iterations").
LATENT_ITERATIONS = 300
PIXEL_ITERATIONS = 2000

# The post-refinement of mgan-fit (``--refine``, on by default after a latent fit): pixel loss,
# pulled toward the latent's maps and, where no fitted photo had a highlight, toward the
# roughness and specular albedo of the pixels that had one. Chosen by bench/refine_study.py
# on the two real captures: without these terms the refinement overfits the fitted views and
# makes the held-out views worse (models/default/README.md, "Real captures").
REFINE_ITERATIONS = 300
REFINE_PRIOR_WEIGHT = 1.0
REFINE_PRIOR_MAPS = (1.0, 1.0, 1.0, 1.0)  # that weight's factor per map: albedo, normal,
                                          # roughness, specular
REFINE_COVERAGE_WEIGHT = 3.0
REFINE_COVERAGE_SIGMA = 0.1
REFINE_COVERAGE_GROUPS = 0  # 0: one coverage-weighted mean for the whole sample
REFINE_SEAM_WEIGHT = 0.0    # the refinement's weight of the wrap's steps (--refine-seam)
# mgan-fit --tileable without --refine-seam refines with each of these weights, closes the wrap
# after each (the tile stage) and keeps the result that tiles and renders the fitted views best:
# a small weight keeps structure that runs across the wrap (a bevel the ramp alone flattens),
# and where it pulls the border pixels toward each other instead, putting the step a line
# inside where the ramp cannot close it, the result does not tile and 0 wins
# (docs/benchmarks.md, "Seams").
REFINE_SEAM_CANDIDATES = (0.0, 0.01)
REFINE_LR = 0.01
REFINE_SELECT_DIVISOR = 3   # the choice between regularized and plain runs 1/3 of the iterations
                            # (at 100 and 300 iterations it chose the same on the three captures
                            # measured)


def refine_config(iterations: int = REFINE_ITERATIONS, clamps: Clamps = PAPER_CLAMPS, *,
                  prior_weight: float = REFINE_PRIOR_WEIGHT,
                  coverage_weight: float = REFINE_COVERAGE_WEIGHT,
                  coverage_sigma: float = REFINE_COVERAGE_SIGMA,
                  coverage_groups: int = REFINE_COVERAGE_GROUPS, seam_weight: float = 0.0,
                  prior_map_weights: tuple[float, float, float, float] = REFINE_PRIOR_MAPS,
                  seed: int = 0) -> PixelFitConfig:
    """The :class:`PixelFitConfig` of the post-refinement (pixel loss only, see above)."""
    return PixelFitConfig(iterations=iterations, lr=REFINE_LR, feature_weight=0.0, clamps=clamps,
                          prior_weight=prior_weight, coverage_weight=coverage_weight,
                          coverage_sigma=coverage_sigma, coverage_groups=coverage_groups,
                          seam_weight=seam_weight, prior_map_weights=prior_map_weights, seed=seed)


@dataclass
class Views:
    """Photos and geometry of the views to fit, as tensors on one device.

    Attributes:
        images: ``[V, 3, R, R]`` gamma-encoded photos in [0, 1].
        camera_pos, light_pos: ``[V, 3]`` cm.
        light_power: ``[3]``.
        image_size: material width, cm.
        names: one name per view.
    """

    images: torch.Tensor
    camera_pos: torch.Tensor
    light_pos: torch.Tensor
    light_power: torch.Tensor
    image_size: float
    names: list[str] = field(default_factory=list)
    _geometry: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def geometry(self, starts: int = 1) -> FlashGeometry:
        """The direction fields of these views, repeated for ``starts`` materials (start-major),
        computed once: the views do not change during a fit."""
        if starts not in self._geometry:
            r = self.resolution
            self._geometry[starts] = flash_geometry(
                self.camera_pos.repeat(starts, 1), self.light_pos.repeat(starts, 1),
                self.image_size, r, r, dtype=self.images.dtype, device=self.images.device)
        return self._geometry[starts]

    @classmethod
    def from_capture(cls, capture: Capture, device: torch.device | str = "cpu") -> Views:
        """The views of a :class:`mgan_runtime.capture.Capture` (already selected and sized)."""
        f = dict(dtype=torch.float32, device=device)
        return cls(torch.as_tensor(capture.images, **f), torch.as_tensor(capture.camera_pos, **f),
                   torch.as_tensor(capture.light_pos, **f), torch.as_tensor(capture.light_power, **f),
                   float(capture.image_size), list(capture.names))

    def subset(self, index) -> Views:
        """The views at positions ``index`` (a list of ints), as new :class:`Views`."""
        idx = [int(i) for i in index]
        t = torch.as_tensor(idx, device=self.images.device)
        return Views(self.images.index_select(0, t), self.camera_pos.index_select(0, t),
                     self.light_pos.index_select(0, t), self.light_power, self.image_size,
                     [self.names[i] for i in idx] if self.names else [])

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def resolution(self) -> int:
        return int(self.images.shape[-1])


@dataclass
class FitState:
    """Everything needed to continue a latent fit (numpy and plain types only).

    ``rows`` are the starts still being optimized (two during the "auto" warm-up, one after).
    ``optimizer`` holds Adam's moments: ``{"<param>.<key>": array}`` with param ``w`` or
    ``noise_XX`` and key ``exp_avg``, ``exp_avg_sq``, ``step``.
    """

    iteration: int                          # next iteration to run
    stage: str                              # "select" (two starts) or "fit"
    rows: list[str]                         # start names of the rows
    w_plus: np.ndarray                      # [S, num_ws, w_dim]
    noise: list[np.ndarray]                 # num_layers x [S, 1, r, r]
    optimizer: dict                         # Adam state (empty for the sign step)
    best_w_plus: np.ndarray                 # [S, num_ws, w_dim]
    best_noise: list[np.ndarray]            # num_layers x [S, 1, r, r]
    best_loss: list[float]                  # per row: lowest pixel MSE seen
    best_iteration: list[int]               # per row
    history: list[dict]                     # per row: {"loss", "pixel", "feature", "phase"} lists
    selection: dict                         # after the warm-up: {"losses", "chosen", ...}
    config: dict                            # FitConfig.to_dict() of the run


@dataclass
class FitResult:
    """What :func:`fit_latent` returns.

    ``latent`` is the best latent seen and ``maps`` its decoded, clamped maps ``[9, R, R]``.
    ``history`` holds the kept start's per-iteration total loss, pixel MSE, feature loss and
    phase; ``status`` is "done", "stopped" (callback or abort flag) or "nan".
    """

    latent: LatentCode
    maps: np.ndarray
    history: dict
    best_loss: float
    best_iteration: int
    start: str
    selection: dict
    iterations: int
    seconds: float
    seconds_per_iteration: float
    status: str
    message: str
    state: FitState


@dataclass
class EmbedResult:
    """One latent space of :func:`embed_maps`: the latent, its maps and errors."""

    space: str
    latent: LatentCode
    maps: np.ndarray            # [9, R, R] clamped decode
    map_rmse: dict              # {"albedo", "normal", "roughness", "specular", "mean"}
    loss: float                 # final map MSE
    history: list[float]
    seconds: float


@dataclass
class PixelFitResult:
    """What :func:`fit_pixels` returns: the best maps ``[9, R, R]`` and the loss history."""

    maps: np.ndarray
    history: dict
    best_loss: float
    best_iteration: int
    iterations: int
    seconds: float
    seconds_per_iteration: float
    status: str
    message: str
    validation: dict | None = None  # with validation views: names, start_mse, best_mse,
                                    # best_iteration, history [[iteration, mse], ...]
