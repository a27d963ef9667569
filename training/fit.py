"""Fitting a material to flash photos: GAN latent optimization (the paper) and its baselines.

**Latent fit** (:func:`fit_latent`, reference section 4). The variables are W+ ``[S, num_ws,
w_dim]`` and the ``num_layers`` noise maps ``[S, 1, r, r]`` of a frozen generator; the maps
``G.synthesis(W+, noise)`` are clamped (:class:`mgan_runtime.maps.Clamps`, roughness clamp
configurable) and rendered by the torch flash renderer at the capture's views, and the loss is

    L = lambda1 · mean((R - T)²) + lambda2 · L_feat,
    L_feat = sum_l w_l² · sum((phi_l(R) - phi_l(T))²) / sum_l numel(phi_l(T)),

the pixel MSE in gamma space over views, channels and pixels plus the paper's feature loss
(mean over the concatenation of ``w_l · phi_l`` for the four layers relu1_1, relu1_2, relu3_2,
relu4_2 of :mod:`mgan_training.vgg`, or its weight-free fallback). The target features are
computed once. The layer weights depend on the phase: ``[1, 1, 4, 8] / 14`` while W+ is
optimized, ``[8, 8, 2, 1] / 19`` while the noise is, ``[1, 1, 1, 1] / 8`` when both are.

Strategies (which variables an iteration updates): 1 = W+ only (the noise stays at its start),
2 = W+ and noise together, 3 (default) = alternately ``latent_steps`` iterations of W+ and
``noise_steps`` of noise (iteration ``i`` updates W+ iff ``i mod (nL + nN) < nL``).

Optimizers: ``"adam"`` (default) is one persistent ``torch.optim.Adam`` with a W+ group and a
noise group; ``"sign"`` reproduces the authors' code, which builds a new Adam at every
iteration: every update is Adam's first step, ``-lr · g / (|g| + eps)``, an elementwise sign
step of size lr (:class:`SignAdam`, reference section 4.1). lr is 0.02 as in the paper.

Starts (reference sections 1.5 and 4.3): the mean latent (``w_avg`` in every row, zero noise)
and the low-roughness latent. With ``init="auto"`` both are optimized together as a batch of
two latents for ``select_iterations`` iterations (Adam and the sign step are elementwise, so
this is exactly two independent runs). On a CUDA device they are one batch of two latents (one
generator, render and VGG pass for both); on the CPU, and when a batch runs out of memory, they
are evaluated one after the other inside each iteration, with the same result and one
optimizer step (on this CPU a batch of two took 7.8 s per iteration against 2 x 3.3 s).
The start whose pixel loss, averaged over the last ``select_window`` iterations, is lower is
kept and continues with its
optimizer state: the authors compared one noisy last-iteration value and threw the warm-up away
(reference section 8, item 8). The warm-up counts towards ``iterations``.

The result is the best latent seen (lowest pixel MSE, which unlike the total loss does not
change its weights between phases). A callback sees every iteration and may stop the run; an
abort flag stops it too; a non-finite loss stops it with the best latent kept. A
:class:`FitState` snapshot (numpy only) lets a run continue where it stopped.

**Embedding** (:func:`embed_maps`): fits the latent to known maps (map-space MSE on the four
encoded map images), in W (one w for all rows), then W+ from the W solution, then W+ and noise
(W+N) from the W+ solution: the paper's Figure 6 comparison, and the start of a fit from given
maps ("Ours+" with a feed-forward prediction).

**Per-pixel** (:func:`fit_pixels`): the maps themselves are the variables (persistent Adam,
lr 0.01, projected back into the clamps after every step). From a random start it is the
classic per-pixel baseline (same loss as the latent fit, joint layer weights); from the latent
fit's maps with the pixel loss only it is the paper's post-refinement, and after
:func:`upsample_maps` the newer code's refinement at 512 and 1024.

Precision: ``precision="bf16"`` runs the generator and the feature network in bfloat16, on
bf16 copies of their weights (the caller's modules are not changed); W+, noise, the optimizer
state, the renderer and the pixel loss stay float32, and the feature differences are summed in
float32. bf16 weights were measured faster than autocast, which re-casts every weight at every
call; channels_last copies of both networks (``channels_last=True``, the default) were measured
about 2x faster than NCHW on this CPU (``bench/fit_speed.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from mgan_runtime import maps as M
from mgan_runtime.capture import Capture
from mgan_runtime.errors import MganError, ModelError
from mgan_runtime.fileio import resize
from mgan_runtime.latent import noise_name
from mgan_runtime.mapio import maps_to_images

from .device import (  # noqa: F401 (re-exported)
    BF16_MIN_RESOLUTION,
    BF16_MIN_SPEEDUP,
    PRECISIONS,
    choose_precision,
    cpu_has_fast_bf16,
    model_copy,
    precision_dtype,
    resolve_device,
    resolve_precision,
)
from .latents import LatentCode, low_roughness_maps, mean_latent, mean_w  # noqa: F401 (re-exported)
from .render import FlashGeometry, clamp_maps, flash_geometry, normal_from_xy, render_flash
from .vgg import DEFAULT_FEATURE_WEIGHTS

log = logging.getLogger(__name__)

STRATEGIES = {1: "W+ only", 2: "W+ and noise jointly", 3: "alternate W+ and noise"}
OPTIMIZERS = ("adam", "sign")
INITS = ("auto", "mean", "low_roughness")
LATENT_SPACES = ("w", "w+", "w+n")
MAP_NAMES = M.MAP_NAMES

Callback = Callable[[int, dict], Any]


def _positive_int(name, v, minimum=1):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < minimum:
        raise MganError(f"{name} must be an integer >= {minimum}, found {v!r}")


def _check_common(cfg, name):
    if cfg.precision not in PRECISIONS:
        raise MganError(f"{name}.precision must be one of {PRECISIONS}, found {cfg.precision!r}")
    if not isinstance(cfg.clamps, M.Clamps):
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


def _check_layer_weights(name, w):
    if len(w) != 4 or not all(math.isfinite(float(x)) and float(x) >= 0 for x in w):
        raise MganError(f"{name} must be 4 non-negative numbers, found {list(w)}")


# ---------------------------------------------------------------------------------------------
# Configs and records


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_latent`. The defaults are the paper's, with the fixes above."""

    iterations: int = 2000                 # total iterations, the two-start warm-up included
    strategy: int = 3                      # 1: W+ only; 2: W+ and noise together; 3: alternate
    latent_steps: int = 10                 # strategy 3: W+ iterations per cycle
    noise_steps: int = 10                  # strategy 3: noise iterations per cycle
    lr: float = 0.02                       # learning rate of W+ and noise (the paper)
    optimizer: str = "adam"                # "adam" (persistent) or "sign" (authors' re-created Adam)
    betas: tuple[float, float] = (0.9, 0.999)  # Adam betas (the sign step does not use them)
    eps: float = 1e-8                      # Adam epsilon
    pixel_weight: float = 1.0              # lambda1, weight of the gamma-space pixel MSE
    feature_weight: float | None = None    # lambda2; None: the extractor's default (vgg.py)
    latent_layer_weights: tuple[float, ...] = (1 / 14, 1 / 14, 4 / 14, 8 / 14)  # W+ phase
    noise_layer_weights: tuple[float, ...] = (8 / 19, 8 / 19, 2 / 19, 1 / 19)   # noise phase
    joint_layer_weights: tuple[float, ...] = (0.125, 0.125, 0.125, 0.125)      # strategy 2
    clamps: M.Clamps = M.PAPER_CLAMPS      # value ranges after the generator (roughness clamp)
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
    clamps: M.Clamps = M.PAPER_CLAMPS      # clamps applied to the generator output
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
    clamps: M.Clamps = M.PAPER_CLAMPS      # the maps are projected into these after each step
    init: str = "random"                   # start without init maps: "random" or "const"
    precision: str = "fp32"                # "fp32" or "bf16" feature network
    channels_last: bool = True             # channels_last feature network
    seed: int = 0                          # seed of the random start

    def __post_init__(self):
        _positive_int("PixelFitConfig.iterations", self.iterations, 0)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise MganError(f"PixelFitConfig.lr must be > 0, found {self.lr!r}")
        if self.init not in ("random", "const"):
            raise MganError(f"PixelFitConfig.init must be 'random' or 'const', found {self.init!r}")
        _check_loss_weights("PixelFitConfig", self.pixel_weight, self.feature_weight)
        _check_layer_weights("PixelFitConfig.layer_weights", self.layer_weights)
        _check_common(self, "PixelFitConfig")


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


# ---------------------------------------------------------------------------------------------
# Small pieces


class SignAdam(torch.optim.Optimizer):
    """The authors' optimizer: ``torch.optim.Adam`` built anew at every iteration.

    A fresh Adam's first step is ``m̂ = g``, ``v̂ = g²`` (bias-corrected), so the update is
    ``p -= lr · g / (|g| + eps)``: an elementwise sign step of size lr (reference section 4.1).
    This class makes that step without rebuilding anything; it keeps no state.
    """

    def __init__(self, params, lr: float = 0.02, eps: float = 1e-8):
        super().__init__(params, dict(lr=lr, eps=eps))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    p.addcdiv_(p.grad, p.grad.abs().add_(group["eps"]), value=-group["lr"])
        return loss


def make_optimizer(kind: str, groups, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
    """``"adam"``: persistent ``torch.optim.Adam``; ``"sign"``: :class:`SignAdam`."""
    if kind == "adam":
        return torch.optim.Adam(groups, lr=lr, betas=tuple(betas), eps=eps)
    if kind == "sign":
        return SignAdam(groups, lr=lr, eps=eps)
    raise MganError(f"optimizer must be one of {OPTIMIZERS}, found {kind!r}")


def phase_of(strategy: int, iteration: int, latent_steps: int = 10, noise_steps: int = 10) -> str:
    """Which variables iteration ``iteration`` updates: "w", "noise" or "joint".

    Strategy 1: always "w"; 2: always "joint"; 3: "w" when ``iteration mod (nL + nN) < nL``,
    else "noise".
    """
    if strategy == 1:
        return "w"
    if strategy == 2:
        return "joint"
    if strategy == 3:
        return "w" if iteration % (latent_steps + noise_steps) < latent_steps else "noise"
    raise MganError(f"strategy must be 1, 2 or 3, found {strategy!r}")


def layer_weights_of(config: FitConfig, phase: str) -> tuple[float, ...]:
    """The feature-layer weights of a phase ("w", "noise", "joint")."""
    return {"w": config.latent_layer_weights, "noise": config.noise_layer_weights,
            "joint": config.joint_layer_weights}[phase]


def smoothed(values: Sequence[float], window: int) -> float:
    """Mean of the last ``window`` finite values (inf when there are none)."""
    v = [float(x) for x in list(values)[-int(window):] if math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.inf


def choose_start(histories: Mapping[str, Sequence[float]], window: int) -> tuple[str, dict]:
    """Pick the start with the lowest smoothed loss.

    Args:
        histories: ``{start name: per-iteration loss}``.
        window: iterations averaged at the end of each history.

    Returns:
        ``(chosen name, {name: smoothed loss})``.
    """
    scores = {name: smoothed(h, window) for name, h in histories.items()}
    chosen = min(scores, key=lambda k: scores[k])
    return chosen, scores


def precision_probe(G: nn.Module, extractor: nn.Module | None, device: torch.device, *,
                    channels_last: bool = True, views: int = 2, repeats: int = 2):
    """A function ``probe(precision) -> seconds`` that times what dominates a fit iteration: the
    generator and the feature network, forward and backward to W+, at batch 1 and ``views``
    images (best of ``repeats`` after one untimed call)."""
    code = mean_latent(G)
    noise = [n.to(device) for n in code.noise]

    def probe(precision: str) -> float:
        Gx = model_copy(G, precision, channels_last)
        Ex = model_copy(extractor, precision, channels_last) if extractor is not None else None
        best = math.inf
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            w = code.w_plus.to(device).requires_grad_(True)
            img = (_synth(Gx, w, noise, False)[:, :3].clamp(-1, 1) + 1) * 0.5
            img = img.repeat(views, 1, 1, 1)
            if Ex is not None:
                x = img.to(precision_dtype(precision))
                if channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                loss = sum(f.float().square().mean() for f in Ex(x))
            else:
                loss = img.square().mean()
            loss.backward()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if k:
                best = min(best, time.perf_counter() - t0)
        return best

    return probe


def _aborted(abort) -> bool:
    if abort is None:
        return False
    if hasattr(abort, "is_set"):
        return bool(abort.is_set())
    return bool(abort())


class _FrozenModule:
    """Context: a module's parameters do not require grad inside (restored on exit)."""

    def __init__(self, module: nn.Module | None):
        self.module = module
        self.saved = []

    def __enter__(self):
        if self.module is not None:
            self.saved = [p.requires_grad for p in self.module.parameters()]
            self.module.requires_grad_(False)
        return self

    def __exit__(self, *exc):
        if self.module is not None:
            for p, r in zip(self.module.parameters(), self.saved):
                p.requires_grad_(r)
        return False


def map_images(maps: torch.Tensor) -> list[torch.Tensor]:
    """The four encoded map images of ``[S, 9, H, W]`` maps (already clamped), each ``[S, 3, H, W]``
    in [0, 1]: albedo, normal ``(n + 1) / 2``, roughness (grey, 3 channels), specular."""
    enc = (maps + 1) * 0.5
    n = normal_from_xy(maps[:, M.NORMAL])
    return [enc[:, M.ALBEDO], (n + 1) * 0.5, enc[:, M.ROUGHNESS].expand(-1, 3, -1, -1),
            enc[:, M.SPECULAR]]


def map_rmse(pred: np.ndarray, target: np.ndarray) -> dict:
    """RMSE of the four encoded map images (albedo, normal (n+1)/2, roughness, specular).

    Args:
        pred, target: ``[9, H, W]`` maps in [-1, 1] (resized to the target's size if needed).

    Returns:
        ``{"albedo", "normal", "roughness", "specular", "mean"}`` (mean of the four).
    """
    pred = M.check_maps(pred, "predicted maps").reshape(9, *np.shape(pred)[-2:])
    target = M.check_maps(target, "target maps").reshape(9, *np.shape(target)[-2:])
    if pred.shape != target.shape:
        pred = np.clip(resize(pred, target.shape[1:]), -1, 1)
    a, b = maps_to_images(pred), maps_to_images(target)
    out = {k: float(np.sqrt(np.mean((a[k].astype(np.float64) - b[k]) ** 2))) for k in MAP_NAMES}
    out["mean"] = float(np.mean([out[k] for k in MAP_NAMES]))
    return out


def upsample_maps(maps: np.ndarray, resolution: int) -> np.ndarray:
    """Resize maps ``[9, H, W]`` to ``[9, R, R]`` (Lanczos, as the newer code), clipped to [-1, 1]."""
    maps = M.check_maps(maps).reshape(9, *np.shape(maps)[-2:])
    if maps.shape[1] == resolution and maps.shape[2] == resolution:
        return maps.copy()
    return np.clip(resize(maps, (resolution, resolution)), -1.0, 1.0).astype(np.float32)


def render_views(maps: torch.Tensor, views: Views, clamps: M.Clamps) -> torch.Tensor:
    """Render ``S`` materials ``[S, 9, R, R]`` at every view: ``[S * V, 3, R, R]`` (start-major)."""
    s, v = maps.shape[0], len(views)
    if s > 1:
        maps = maps.repeat_interleave(v, 0)
    return render_flash(maps, None, None, views.light_power, views.image_size, clamps=clamps,
                        geometry=views.geometry(s))


class _SquaredDistance(torch.autograd.Function):
    """Per start ``s``: ``sum((f[s·V:(s+1)·V] - t)²)`` in float32, for features ``f [S·V, ...]``
    and constant targets ``t [V, ...]``, with the backward ``2 g (f - t)`` in ``f``'s own memory
    layout. (``mse_loss`` on slices was measured 3-7x slower on channels_last bf16 tensors:
    its backward and the slices' zero-filled gradients come back NCHW, and adding them to the
    channels_last gradients is slow.)"""

    @staticmethod
    def forward(ctx, f, t, s):
        v = t.shape[0]
        if s == 1:
            d = f - t
        else:
            d = torch.empty_like(f)
            for i in range(s):
                torch.sub(f[i * v:(i + 1) * v], t, out=d[i * v:(i + 1) * v])
        ctx.save_for_backward(d)
        ctx.s = s
        return torch.stack([torch.linalg.vector_norm(d[i * v:(i + 1) * v], dtype=torch.float32).square()
                            for i in range(s)])

    @staticmethod
    def backward(ctx, g):
        (d,) = ctx.saved_tensors
        scale = (2 * g).to(d.dtype)
        if ctx.s == 1:
            return d * scale[0], None, None
        v = d.shape[0] // ctx.s
        out = torch.empty_like(d)
        for i in range(ctx.s):
            torch.mul(d[i * v:(i + 1) * v], scale[i], out=out[i * v:(i + 1) * v])
        return out, None, None


def squared_distance(f: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[S]`` float32 sums ``sum((f_s - t)²)`` of features ``f [S·V, ...]`` against ``t [V, ...]``."""
    return _SquaredDistance.apply(f, t.detach(), f.shape[0] // t.shape[0])


class FitLoss:
    """``lambda1 · pixel MSE + lambda2 · feature loss`` against fixed photos (module docstring).

    The photos' features are computed once, at construction.

    Args:
        views: the photos to match.
        extractor: :mod:`mgan_training.vgg` extractor, or None for the pixel loss alone.
        pixel_weight, feature_weight: lambda1 and lambda2 (None: the extractor's default).
        precision: "bf16" runs the extractor in bf16 (a copy).
        channels_last: feed the extractor channels_last tensors.
    """

    def __init__(self, views: Views, extractor: nn.Module | None, pixel_weight: float = 1.0,
                 feature_weight: float | None = None, precision: str = "fp32",
                 channels_last: bool = False):
        self.views = views
        self.device = views.images.device
        self.dtype = precision_dtype(precision)
        self.channels_last = channels_last
        self.pixel_weight = float(pixel_weight)
        if extractor is not None and feature_weight is None:
            feature_weight = DEFAULT_FEATURE_WEIGHTS.get(getattr(extractor, "kind", ""), 0.1)
        self.feature_weight = float(feature_weight or 0.0)
        self.extractor = None
        self.kind = getattr(extractor, "kind", "none")
        self.targets: list[torch.Tensor] = []
        self.numel = 1
        if extractor is not None and self.feature_weight > 0:
            self.extractor = model_copy(extractor.to(self.device), precision, channels_last)
            with torch.no_grad():
                self.targets = [t.detach() for t in self._features(views.images)]
            self.numel = sum(int(t.numel()) for t in self.targets)

    def _features(self, images: torch.Tensor) -> list[torch.Tensor]:
        images = images.to(self.dtype)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        return self.extractor(images)

    def __call__(self, renders: torch.Tensor, layer_weights: Sequence[float]):
        """Loss of ``S`` renders at the views.

        Args:
            renders: ``[S * V, 3, R, R]`` start-major.
            layer_weights: the four feature-layer weights.

        Returns:
            ``(total, pixel, feature)``, each ``[S]``.
        """
        v = len(self.views)
        s = renders.shape[0] // v
        photos = self.views.images
        pixel = (renders.reshape(s, v, *photos.shape[1:]) - photos).square().mean(dim=(1, 2, 3, 4))
        if self.extractor is None:
            return self.pixel_weight * pixel, pixel, torch.zeros_like(pixel)
        feature = torch.zeros_like(pixel)
        for w, f, t in zip(layer_weights, self._features(renders), self.targets):
            if w == 0:
                continue
            d = squared_distance(f, t)
            feature = feature + (float(w) ** 2) * d
        feature = feature / self.numel
        return self.pixel_weight * pixel + self.feature_weight * feature, pixel, feature


# ---------------------------------------------------------------------------------------------
# Latent variables and their optimization loop


def _t(x, device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)


class _LatentRows:
    """``S`` latents being optimized: leaf W+ (or W) and noise tensors, their optimizer, bests
    and histories. ``space`` "w" stores one row of w broadcast to every W+ row."""

    def __init__(self, names, w_plus, noise, *, optimizer, lr, betas, eps, device, space="w+"):
        self.names = list(names)
        self.space = space
        self.num_ws = int(w_plus.shape[1])
        w = w_plus[:, :1] if space == "w" else w_plus
        self.w = w.detach().to(device, torch.float32).clone().requires_grad_(True)
        self.noise = [n.detach().to(device, torch.float32).clone().requires_grad_(True)
                      for n in noise]
        self.kind = optimizer
        self.opt = make_optimizer(optimizer, [{"params": [self.w]}, {"params": self.noise}],
                                  lr, betas, eps)
        s = len(self.names)
        self.best_w = self.w_plus().detach().clone()
        self.best_noise = [n.detach().clone() for n in self.noise]
        self.best_loss = [math.inf] * s
        self.best_it = [-1] * s
        self.history = [{"loss": [], "pixel": [], "feature": [], "phase": []} for _ in range(s)]

    @property
    def size(self) -> int:
        return len(self.names)

    def w_plus(self, rows: slice | None = None) -> torch.Tensor:
        w = self.w if rows is None else self.w[rows]
        return w.expand(-1, self.num_ws, -1) if self.space == "w" else w

    def noise_rows(self, rows: slice | None = None) -> list[torch.Tensor]:
        return self.noise if rows is None else [n[rows] for n in self.noise]

    def set_phase(self, phase: str, train_noise: bool = True) -> None:
        self.w.requires_grad_(phase in ("w", "joint"))
        for n in self.noise:
            n.requires_grad_(train_noise and phase in ("noise", "joint"))

    def record(self, iteration, stats: np.ndarray, phase) -> None:
        """Histories and bests from ``stats`` ``[3, S]`` (total, pixel, feature) on the host."""
        tot, pix, feat = stats
        for s in range(self.size):
            h = self.history[s]
            h["loss"].append(float(tot[s]))
            h["pixel"].append(float(pix[s]))
            h["feature"].append(float(feat[s]))
            h["phase"].append(phase)
            if pix[s] < self.best_loss[s]:
                self.best_loss[s] = float(pix[s])
                self.best_it[s] = int(iteration)
                with torch.no_grad():
                    self.best_w[s].copy_(self.w_plus()[s])
                    for b, n in zip(self.best_noise, self.noise):
                        b[s].copy_(n[s])

    def best_code(self, s: int) -> LatentCode:
        return LatentCode(self.best_w[s:s + 1].detach().cpu().clone(),
                          [b[s:s + 1].detach().cpu().clone() for b in self.best_noise], self.names[s])

    def select(self, k: int) -> _LatentRows:
        """A one-row copy of row ``k`` with its optimizer state, bests and history."""
        new = _LatentRows.__new__(_LatentRows)
        new.names = [self.names[k]]
        new.space, new.num_ws, new.kind = self.space, self.num_ws, self.kind
        new.w = self.w.detach()[k:k + 1].clone().requires_grad_(True)
        new.noise = [n.detach()[k:k + 1].clone().requires_grad_(True) for n in self.noise]
        defaults = self.opt.defaults
        if self.kind == "adam":
            new.opt = torch.optim.Adam([{"params": [new.w]}, {"params": new.noise}], lr=defaults["lr"],
                                       betas=defaults["betas"], eps=defaults["eps"])
            for old_p, new_p in zip([self.w] + self.noise, [new.w] + new.noise):
                st = self.opt.state.get(old_p)
                if st:
                    new.opt.state[new_p] = {key: (val[k:k + 1].clone() if key != "step" else val.clone())
                                            for key, val in st.items()}
        else:
            new.opt = SignAdam([{"params": [new.w]}, {"params": new.noise}], lr=defaults["lr"],
                               eps=defaults["eps"])
        new.best_w = self.best_w[k:k + 1].clone()
        new.best_noise = [b[k:k + 1].clone() for b in self.best_noise]
        new.best_loss = [self.best_loss[k]]
        new.best_it = [self.best_it[k]]
        new.history = [self.history[k]]
        return new

    # -- snapshot / restore ------------------------------------------------------------------

    def params(self) -> list[tuple[str, torch.Tensor]]:
        return [("w", self.w)] + [(noise_name(i), n) for i, n in enumerate(self.noise)]

    def optimizer_state(self) -> dict:
        out = {}
        if self.kind != "adam":
            return out
        for name, p in self.params():
            for key, val in self.opt.state.get(p, {}).items():
                out[f"{name}.{key}"] = val.detach().cpu().numpy().astype(np.float32)
        return out

    def load_optimizer_state(self, state: Mapping) -> None:
        if self.kind != "adam" or not state:
            return
        for name, p in self.params():
            st = {key: torch.as_tensor(state[f"{name}.{key}"], dtype=torch.float32)
                  for key in ("step", "exp_avg", "exp_avg_sq") if f"{name}.{key}" in state}
            if st:
                st["step"] = st["step"].reshape(())
                st["exp_avg"] = st["exp_avg"].to(p.device)
                st["exp_avg_sq"] = st["exp_avg_sq"].to(p.device)
                self.opt.state[p] = st


def _state_of(rows: _LatentRows, iteration, stage, selection, config) -> FitState:
    return FitState(
        iteration=int(iteration), stage=stage, rows=list(rows.names),
        w_plus=rows.w_plus().detach().cpu().numpy().copy(),
        noise=[n.detach().cpu().numpy().copy() for n in rows.noise],
        optimizer=rows.optimizer_state(),
        best_w_plus=rows.best_w.detach().cpu().numpy().copy(),
        best_noise=[b.detach().cpu().numpy().copy() for b in rows.best_noise],
        best_loss=list(rows.best_loss), best_iteration=list(rows.best_it),
        history=[{k: list(v) for k, v in h.items()} for h in rows.history],
        selection=dict(selection), config=dict(config))


def _rows_from_state(state: FitState, config: FitConfig, device) -> _LatentRows:
    rows = _LatentRows(state.rows, _t(state.w_plus, device), [_t(n, device) for n in state.noise],
                       optimizer=config.optimizer, lr=config.lr, betas=config.betas,
                       eps=config.eps, device=device)
    rows.load_optimizer_state(state.optimizer)
    with torch.no_grad():
        rows.best_w.copy_(_t(state.best_w_plus, device))
        for b, n in zip(rows.best_noise, state.best_noise):
            b.copy_(_t(n, device))
    rows.best_loss = [float(x) for x in state.best_loss]
    rows.best_it = [int(x) for x in state.best_iteration]
    rows.history = [{k: list(v) for k, v in h.items()} for h in state.history]
    return rows


def _is_oom(exc: BaseException) -> bool:
    return isinstance(exc, torch.OutOfMemoryError) or "out of memory" in str(exc).lower()


def _optimize(rows: _LatentRows, objective, start: int, stop: int, *, strategy, latent_steps,
              noise_steps, stage, batched, callback, abort, snapshot, train_noise=True):
    """Run iterations ``start … stop-1``. Returns ``(status, next_iteration, batched, message)``."""
    it = start
    while it < stop:
        if _aborted(abort):
            return "stopped", it, batched, "stopped by the abort flag"
        phase = phase_of(strategy, it, latent_steps, noise_steps)
        rows.set_phase(phase, train_noise)
        rows.opt.zero_grad(set_to_none=True)
        try:
            if batched or rows.size == 1:
                total, pixel, feature = objective(rows.w_plus(), rows.noise_rows(), phase)
                # one host synchronization per iteration: the finite check and the records
                stats = torch.stack([total, pixel, feature]).detach().double().cpu().numpy()
                if not np.isfinite(stats[0]).all():
                    return "nan", it, batched, _nan_message(it, stats[0], rows)
                total.sum().backward()
            else:
                parts = []
                for s in range(rows.size):
                    sl = slice(s, s + 1)
                    t_s, p_s, f_s = objective(rows.w_plus(sl), rows.noise_rows(sl), phase)
                    st = torch.stack([t_s, p_s, f_s]).detach().double().cpu().numpy()
                    if not np.isfinite(st[0]).all():
                        return "nan", it, batched, _nan_message(it, st[0], rows)
                    t_s.sum().backward()
                    parts.append(st)
                stats = np.concatenate(parts, axis=1)
        except RuntimeError as exc:
            if batched and rows.size > 1 and _is_oom(exc):
                log.warning("not enough memory for a batch of %d starts: evaluating them one "
                            "after the other", rows.size)
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
                batched = False
                continue
            raise
        rows.record(it, stats, phase)
        rows.opt.step()
        it += 1
        if callback is not None:
            info = {"stage": stage, "phase": phase, "loss": [float(x) for x in stats[0]],
                    "pixel": [float(x) for x in stats[1]], "rows": list(rows.names),
                    "best_loss": min(rows.best_loss), "iterations": stop, "snapshot": snapshot}
            if callback(it - 1, info):
                return "stopped", it, batched, "stopped by the callback"
    return "done", it, batched, ""


def _nan_message(it, total, rows) -> str:
    best = min(rows.best_loss)
    if math.isfinite(best):
        k = rows.best_loss.index(best)
        kept = f"kept the best latent (iteration {rows.best_it[k]}, pixel MSE {best:.6g})"
    else:
        kept = "no finite loss was seen: kept the starting latent"
    return f"the loss became {float(np.sum(total))} at iteration {it}; {kept}"


# ---------------------------------------------------------------------------------------------
# Starting latents


def initial_latents(G: nn.Module, stored: Mapping | None = None, *, names: Sequence[str] = INITS[1:],
                    embed_iterations: int = 100, seed: int = 0) -> dict[str, LatentCode]:
    """The paper's two starts, from a checkpoint's ``latents`` where it has them.

    Args:
        G: the generator.
        stored: ``checkpoint["latents"]`` (``{name: {"w_plus", "noise"}}``) or None.
        names: which starts ("mean", "low_roughness").
        embed_iterations: a missing "low_roughness" is made by embedding
            :func:`low_roughness_maps` (W+ and noise) from the mean start for this many iterations.
        seed: seed of the mean-w estimate of an untrained generator.

    Returns:
        ``{name: LatentCode}`` (CPU, batch 1).
    """
    stored = dict(stored or {})
    out = {}
    for name in names:
        if name not in INITS[1:]:
            raise MganError(f"unknown start {name!r}; expected one of {INITS[1:]}")
        lat = stored.get(name)
        if lat is not None:
            out[name] = LatentCode(lat["w_plus"][:1].float().cpu(),
                                   [n[:1].float().cpu() for n in lat["noise"]], name)
        elif name == "mean":
            out[name] = mean_latent(G, seed)
        else:
            log.warning("the model has no 'low_roughness' latent: embedding a constant glossy "
                        "material (%d iterations); store it in the checkpoint to skip this",
                        embed_iterations)
            start = out.get("mean") or mean_latent(G, seed)
            res = embed_maps(G, low_roughness_maps(G.config.resolution), start=start,
                             config=EmbedConfig(iterations=embed_iterations, spaces=("w+n",),
                                                strategy=2, seed=seed))
            code = res[-1].latent
            out[name] = LatentCode(code.w_plus, code.noise, name)
    return out


# ---------------------------------------------------------------------------------------------
# Latent fit


def _synth(G, w_plus, noise, fused):
    dt = next(G.parameters()).dtype
    maps = G.synthesis(w_plus.to(dt), [n.to(dt) for n in noise], fused_modconv=fused)
    return maps.float()


@torch.no_grad()
def decode_latent(G: nn.Module, latent: LatentCode, clamps: M.Clamps = M.PAPER_CLAMPS,
                  fused_modconv: bool = False) -> np.ndarray:
    """The clamped maps ``[9, R, R]`` of a latent (float32)."""
    dev = next(G.parameters()).device
    maps = G.synthesis(latent.w_plus.to(dev), [n.to(dev) for n in latent.noise],
                       fused_modconv=fused_modconv).float()
    return clamp_maps(maps, clamps)[0].cpu().numpy()


def fit_latent(
    G: nn.Module,
    views: Views,
    config: FitConfig = FitConfig(),
    extractor: nn.Module | None = None,
    starts: Mapping[str, LatentCode] | None = None,
    *,
    callback: Callback | None = None,
    abort=None,
    resume: FitState | None = None,
) -> FitResult:
    """Fit W+ and noise so that the rendered maps match the photos (module docstring).

    Args:
        G: the generator (frozen during the fit; on the device of ``views``).
        views: the photos to fit and their geometry (:meth:`Views.from_capture`).
        config: :class:`FitConfig`.
        extractor: feature network (:func:`mgan_training.vgg.load_feature_extractor`) or None
            for the pixel loss alone.
        starts: ``{name: LatentCode}``; default :func:`initial_latents` for ``config.init``
            ("auto": both, selected after the warm-up). Two or more starts are selected.
        callback: ``callback(iteration, info)`` after every iteration; ``info`` has "stage",
            "phase", "loss" and "pixel" (one per row), "best_loss", "iterations" and
            "snapshot" (a function returning the current :class:`FitState`). A true return
            value stops the run.
        abort: a ``threading.Event`` (or a callable) checked before every iteration.
        resume: a :class:`FitState` to continue (its config must match ``config`` except
            ``iterations`` and performance fields).

    Returns:
        :class:`FitResult` (status "done", "stopped" or "nan"; the best latent in every case).

    Raises:
        MganError: no start, or a resume state of another run.
    """
    device = views.images.device
    cfg = config
    loss_fn = FitLoss(views, extractor, cfg.pixel_weight, cfg.feature_weight, cfg.precision,
                      cfg.channels_last)
    Gx = model_copy(G, cfg.precision, cfg.channels_last)

    def objective(w_plus, noise, phase):
        maps = _synth(Gx, w_plus, noise, cfg.fused_modconv)
        return loss_fn(render_views(maps, views, cfg.clamps), layer_weights_of(cfg, phase))

    if resume is not None:
        _check_resume(resume, cfg)
        rows = _rows_from_state(resume, cfg, device)
        start_it, stage, selection = resume.iteration, resume.stage, dict(resume.selection)
    else:
        if starts is None:
            names = INITS[1:] if cfg.init == "auto" else (cfg.init,)
            starts = initial_latents(G, None, names=names, seed=cfg.seed)
        if not starts:
            raise MganError("fit_latent: no starting latent")
        names = list(starts)
        rows = _LatentRows(names, torch.cat([starts[n].w_plus for n in names]),
                           [torch.cat(z) for z in zip(*(starts[n].noise for n in names))],
                           optimizer=cfg.optimizer, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps,
                           device=device)
        start_it, selection = 0, {}
        stage = "select" if len(names) > 1 else "fit"
    n_sel = min(cfg.select_iterations, cfg.iterations)
    state_box = {"rows": rows, "stage": stage, "it": start_it}

    def snapshot():
        r = state_box["rows"]
        return _state_of(r, state_box["it"], state_box["stage"], selection, cfg.to_dict())

    def cb(it, info):
        state_box["it"] = it + 1
        return callback(it, info) if callback is not None else None

    common = dict(strategy=cfg.strategy, latent_steps=cfg.latent_steps, noise_steps=cfg.noise_steps,
                  callback=cb, abort=abort, snapshot=snapshot)
    t0 = time.perf_counter()
    batched = cfg.batch_starts if cfg.batch_starts is not None else device.type == "cuda"
    status, it, message = "done", start_it, ""
    with _FrozenModule(G):
        if stage == "select":
            status, it, batched, message = _optimize(rows, objective, it, n_sel, stage="select",
                                                     batched=batched, **common)
            state_box["it"] = it
            if status == "done":
                chosen, scores = choose_start({n: h["pixel"] for n, h in zip(rows.names, rows.history)},
                                              cfg.select_window)
                selection = {"iterations": n_sel, "window": cfg.select_window,
                             "smoothed_pixel_mse": scores, "chosen": chosen,
                             "batched": bool(batched and rows.size > 1)}
                log.info("start selection after %d iterations: %s -> %s", n_sel,
                         ", ".join(f"{k} {v:.5g}" for k, v in scores.items()), chosen)
                rows = rows.select(rows.names.index(chosen))
                stage = "fit"
                state_box.update(rows=rows, stage=stage)
        if status == "done" and stage == "fit":
            status, it, _, message = _optimize(rows, objective, it, cfg.iterations, stage="fit",
                                               batched=True, **common)
            state_box["it"] = it
    seconds = time.perf_counter() - t0
    ran = it - start_it
    # the row to report: the chosen one, or (stopped during the warm-up) the best so far
    k = int(np.argmin(rows.best_loss)) if rows.size > 1 else 0
    if not math.isfinite(rows.best_loss[k]):  # nothing evaluated: the start itself
        code = LatentCode(rows.w_plus()[k:k + 1].detach().cpu().clone(),
                          [n[k:k + 1].detach().cpu().clone() for n in rows.noise], rows.names[k])
    else:
        code = rows.best_code(k)
    maps = decode_latent(G, code, cfg.clamps, cfg.fused_modconv)
    state = _state_of(rows, it, stage, selection, cfg.to_dict())
    if status == "done":
        message = f"{it} iterations, best pixel MSE {rows.best_loss[k]:.6g} at iteration {rows.best_it[k]}"
    log.info("fit_latent: %s (%.1f s, %.3f s/iteration)", message, seconds, seconds / max(ran, 1))
    return FitResult(latent=code, maps=maps, history=rows.history[k], best_loss=rows.best_loss[k],
                     best_iteration=rows.best_it[k], start=rows.names[k], selection=selection,
                     iterations=it, seconds=seconds, seconds_per_iteration=seconds / max(ran, 1),
                     status=status, message=message, state=state)


_PERF_FIELDS = ("iterations", "precision", "fused_modconv", "channels_last", "batch_starts")


def _check_resume(state: FitState, config: FitConfig) -> None:
    mine = config.to_dict()
    theirs = dict(state.config)
    diff = [k for k in mine if k not in _PERF_FIELDS and theirs.get(k) != mine[k]]
    if diff:
        k = diff[0]
        raise MganError(f"cannot resume: the saved run used {k}={theirs.get(k)!r}, this one "
                        f"{k}={mine[k]!r} (use the same settings, or start over)")
    if state.stage not in ("select", "fit"):
        raise MganError(f"cannot resume: unknown stage {state.stage!r}")


# ---------------------------------------------------------------------------------------------
# Embedding known maps


def embed_maps(
    G: nn.Module,
    maps: np.ndarray,
    config: EmbedConfig = EmbedConfig(),
    start: LatentCode | None = None,
    *,
    callback: Callback | None = None,
    abort=None,
) -> list[EmbedResult]:
    """Fit latents to known maps in each latent space of ``config.spaces``, chained.

    The loss is the mean of the four map-image MSEs (albedo, normal ``(n+1)/2``, roughness,
    specular; :func:`map_images`) of the clamped generator output against the clamped target.
    "w" optimizes one w broadcast to every W+ row with the noise fixed; "w+" the W+ rows; "w+n"
    W+ and noise (``config.strategy``). Each space starts from the previous space's best latent
    (the first from ``start``, default the mean latent), so the error cannot grow along the chain.

    Args:
        G: the generator (frozen).
        maps: ``[9, R, R]`` (or ``[1, 9, R, R]``) target maps at the generator's resolution.
        config: :class:`EmbedConfig`.
        start: initial latent (default :func:`mean_latent`).
        callback: ``callback(iteration, info)`` with ``info["stage"] = "embed-<space>"``.
        abort: flag checked before every iteration.

    Returns:
        one :class:`EmbedResult` per space, in order.

    Raises:
        MapsError / MganError: maps of the wrong size.
    """
    cfg = config
    dev = next(G.parameters()).device
    res = G.config.resolution
    target_np = M.check_maps(maps).reshape(9, *np.shape(maps)[-2:])
    if target_np.shape[1:] != (res, res):
        raise MganError(f"embed: the maps are {target_np.shape[2]}x{target_np.shape[1]} but the "
                        f"generator makes {res}x{res} (resize them first)")
    target = clamp_maps(_t(target_np, dev)[None], cfg.clamps)
    target_imgs = [x.detach() for x in map_images(target)]
    code = start or mean_latent(G, cfg.seed)
    Gx = model_copy(G, cfg.precision, cfg.channels_last)
    results = []
    with _FrozenModule(G):
        for space in cfg.spaces:
            t0 = time.perf_counter()
            rows = _LatentRows([space], code.w_plus.to(dev), [n.to(dev) for n in code.noise],
                               optimizer=cfg.optimizer, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8,
                               device=dev, space="w" if space == "w" else "w+")
            if space == "w":
                # broadcast the mean of the rows (a W+ start is not in W)
                with torch.no_grad():
                    rows.w.copy_(code.w_plus.to(dev).mean(1, keepdim=True))

            def objective(w_plus, noise, phase):
                m = clamp_maps(_synth(Gx, w_plus, noise, cfg.fused_modconv), cfg.clamps)
                err = sum((a - b).square().mean(dim=(1, 2, 3))
                          for a, b in zip(map_images(m), target_imgs)) / 4
                return err, err, torch.zeros_like(err)

            strategy = cfg.strategy if space == "w+n" else 1

            def cb(it, info, _space=space):
                if callback is not None:
                    return callback(it, dict(info, stage=f"embed-{_space}"))
                return None

            status, it, _, message = _optimize(
                rows, objective, 0, cfg.iterations, strategy=strategy, latent_steps=cfg.latent_steps,
                noise_steps=cfg.noise_steps, stage=f"embed-{space}", batched=True, callback=cb,
                abort=abort, snapshot=None, train_noise=space == "w+n")
            if math.isfinite(rows.best_loss[0]):
                new = rows.best_code(0)
                # keep the previous space's latent if this one found nothing better
                if results and rows.best_loss[0] > results[-1].loss:
                    new = results[-1].latent
                code = LatentCode(new.w_plus, new.noise, space)
            else:
                code = LatentCode(rows.w_plus().detach().cpu(), [n.detach().cpu() for n in rows.noise], space)
            out_maps = decode_latent(G, code, cfg.clamps, cfg.fused_modconv)
            loss = min(rows.best_loss[0], results[-1].loss if results else math.inf)
            results.append(EmbedResult(space=space, latent=code, maps=out_maps,
                                       map_rmse=map_rmse(out_maps, target_np), loss=float(loss),
                                       history=list(rows.history[0]["loss"]),
                                       seconds=time.perf_counter() - t0))
            log.info("embed %s: map RMSE %.4f (%d iterations, %s)", space,
                     results[-1].map_rmse["mean"], it, status)
            if status != "done":
                break
    return results


# ---------------------------------------------------------------------------------------------
# Per-pixel optimization


def pixel_start(resolution: int, init: str = "random", seed: int = 0) -> np.ndarray:
    """Start maps of the per-pixel baseline, as the newer official code (reference 4.3).

    Encoded values (t + 1) / 2: albedo 0.5 + N/8, specular 0.04 + N/32, roughness 0.2 + N/16,
    each clipped to [0, 1]; normal x, y = N/4 clipped to [-1, 1]. ``"const"``: without noise.

    Returns:
        float32 ``[9, R, R]`` in [-1, 1].
    """
    g = torch.Generator().manual_seed(int(seed))
    shape = (resolution, resolution)

    def noise(c):
        return torch.randn((c,) + shape, generator=g) if init == "random" else torch.zeros((c,) + shape)

    albedo = (0.5 + noise(3) / 8).clamp(0, 1) * 2 - 1
    normal = (noise(2) / 4).clamp(-1, 1)
    rough = (0.2 + noise(1) / 16).clamp(0, 1) * 2 - 1
    spec = (0.04 + noise(3) / 32).clamp(0, 1) * 2 - 1
    return torch.cat([albedo, normal, rough, spec]).numpy().astype(np.float32)


def fit_pixels(
    views: Views,
    config: PixelFitConfig = PixelFitConfig(),
    extractor: nn.Module | None = None,
    init_maps: np.ndarray | None = None,
    *,
    callback: Callback | None = None,
    abort=None,
    stage: str = "pixels",
) -> PixelFitResult:
    """Optimize the maps directly (no generator): baseline, post-refinement, higher resolution.

    Args:
        views: photos and geometry; their resolution is the maps' resolution.
        config: :class:`PixelFitConfig` (``feature_weight=0`` for the pixel loss alone).
        extractor: feature network or None.
        init_maps: ``[9, R, R]`` start (default :func:`pixel_start` of ``config.init``).
        callback: ``callback(iteration, info)``; a true return value stops.
        abort: flag checked before every iteration.
        stage: label passed to the callback.

    Returns:
        :class:`PixelFitResult` with the best maps seen (lowest pixel MSE).
    """
    cfg = config
    dev = views.images.device
    res = views.resolution
    start = pixel_start(res, cfg.init, cfg.seed) if init_maps is None else \
        M.check_maps(init_maps).reshape(9, *np.shape(init_maps)[-2:])
    if start.shape[1:] != (res, res):
        raise MganError(f"per-pixel fit: the maps are {start.shape[2]}x{start.shape[1]} but the "
                        f"photos are {res}x{res}")
    lo, hi = (torch.as_tensor(b, device=dev).reshape(1, 9, 1, 1) for b in cfg.clamps.bounds())
    x = torch.maximum(torch.minimum(_t(start, dev)[None], hi), lo).requires_grad_(True)
    opt = torch.optim.Adam([x], lr=cfg.lr, betas=tuple(cfg.betas))
    loss_fn = FitLoss(views, extractor, cfg.pixel_weight, cfg.feature_weight, cfg.precision,
                      cfg.channels_last)
    best, best_loss, best_it = x.detach().clone(), math.inf, -1
    hist = {"loss": [], "pixel": [], "feature": []}
    status, message = "done", ""
    t0 = time.perf_counter()
    it = 0
    for it in range(cfg.iterations):
        if _aborted(abort):
            status, message = "stopped", "stopped by the abort flag"
            break
        total, pixel, feature = loss_fn(render_views(x, views, cfg.clamps), cfg.layer_weights)
        stats = torch.cat([total, pixel, feature]).detach().double().cpu().numpy()  # one sync
        if not np.isfinite(stats[0]):
            status = "nan"
            message = (f"the loss became {stats[0]} at iteration {it}; kept the best "
                       f"maps (iteration {best_it})")
            break
        p = float(stats[1])
        hist["loss"].append(float(stats[0]))
        hist["pixel"].append(p)
        hist["feature"].append(float(stats[2]))
        if p < best_loss:
            best_loss, best_it = p, it
            best.copy_(x.detach())
        opt.zero_grad(set_to_none=True)
        total.sum().backward()
        opt.step()
        with torch.no_grad():
            x.copy_(torch.maximum(torch.minimum(x, hi), lo))
        if callback is not None and callback(it, {"stage": stage, "loss": [hist["loss"][-1]],
                                                  "pixel": [p], "best_loss": best_loss,
                                                  "iterations": cfg.iterations}):
            status, message = "stopped", "stopped by the callback"
            it += 1
            break
    else:
        it = cfg.iterations
    seconds = time.perf_counter() - t0
    ran = len(hist["loss"])
    if status == "done":
        message = f"{ran} iterations, best pixel MSE {best_loss:.6g} at iteration {best_it}"
    return PixelFitResult(maps=best[0].cpu().numpy(), history=hist, best_loss=best_loss,
                          best_iteration=best_it, iterations=ran, seconds=seconds,
                          seconds_per_iteration=seconds / max(ran, 1), status=status,
                          message=message)


@torch.no_grad()
def image_loss(maps: np.ndarray, views: Views, clamps: M.Clamps = M.PAPER_CLAMPS) -> float:
    """Pixel MSE (gamma space) of maps ``[9, R, R]`` rendered at ``views``."""
    m = _t(M.check_maps(maps).reshape(1, 9, *np.shape(maps)[-2:]), views.images.device)
    r = render_views(m, views, clamps)
    return float((r - views.images).square().mean())


def latent_from_numpy(w_plus: np.ndarray, noise: Sequence[np.ndarray], name: str = "") -> LatentCode:
    """A :class:`LatentCode` from arrays (``[1, num_ws, w_dim]`` and ``[1, 1, r, r]``)."""
    return LatentCode(torch.as_tensor(np.asarray(w_plus, np.float32)).reshape(1, *np.shape(w_plus)[-2:]),
                      [torch.as_tensor(np.asarray(n, np.float32)).reshape(1, 1, *np.shape(n)[-2:])
                       for n in noise], name)


def check_latent_fits(G: nn.Module, latent: LatentCode, where: str = "latent") -> None:
    """Raise :class:`ModelError` unless a latent's shapes fit the generator."""
    cfg = G.config
    if tuple(latent.w_plus.shape[1:]) != (cfg.num_ws, cfg.w_dim):
        raise ModelError(f"{where}: W+ is {list(latent.w_plus.shape[1:])} but the model takes "
                         f"[{cfg.num_ws}, {cfg.w_dim}]: fitted with another model?")
    got = [tuple(n.shape[1:]) for n in latent.noise]
    want = [tuple(s[1:]) for s in cfg.noise_shapes]
    if got != want:
        raise ModelError(f"{where}: noise shapes {got} do not match the model's {want}")
