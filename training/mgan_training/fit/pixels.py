"""The per-pixel baseline: start maps and the direct optimization of the maps."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch
from torch import nn

from mgan_runtime.errors import MganError
from mgan_runtime.maps import ALBEDO, NORMAL, ROUGHNESS, SPECULAR, check_maps

from .config import REFINE_SELECT_DIVISOR, Callback, PixelFitConfig, PixelFitResult, Views
from .engine import aborted, float_tensor
from .loss import (
    FitLoss,
    albedo_groups,
    coverage_prior,
    highlight_coverage,
    image_loss,
    render_views,
    views_mse,
)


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
    validation: Views | None = None,
    callback: Callback | None = None,
    abort=None,
    stage: str = "pixels",
) -> PixelFitResult:
    """Optimize the maps directly (no generator): baseline, post-refinement, higher resolution.

    The refinement controls of :class:`PixelFitConfig` (all off by default) keep a refinement
    from fitting the views' noise: ``prior_weight`` pulls the maps toward the start,
    ``residual_scale`` only lets a smooth residual change them, and ``validation`` views (photos
    not in ``views``) choose the iterate: the maps kept are those of the lowest validation MSE,
    the start included, so a refinement that does not help them returns the start unchanged.

    Args:
        views: photos and geometry; their resolution is the maps' resolution.
        config: :class:`PixelFitConfig` (``feature_weight=0`` for the pixel loss alone).
        extractor: feature network or None.
        init_maps: ``[9, R, R]`` start (default :func:`pixel_start` of ``config.init``).
        validation: views only evaluated (same resolution), every ``config.validation_every``
            iterations; with ``config.patience`` the fit stops once they stop improving.
        callback: ``callback(iteration, info)``; a true return value stops.
        abort: flag checked before every iteration.
        stage: label passed to the callback.

    Returns:
        :class:`PixelFitResult` with the best maps seen: lowest pixel MSE plus the prior and
        coverage terms (when used), or lowest validation MSE with ``validation``.
    """
    cfg = config
    dev = views.images.device
    start = _start_maps(init_maps, cfg, views, validation)
    var = _MapVariable(float_tensor(start, dev)[None], cfg.clamps, int(cfg.residual_scale))
    opt = torch.optim.Adam([var.x], lr=cfg.lr, betas=tuple(cfg.betas))
    loss_fn = FitLoss(views, extractor, cfg.pixel_weight, cfg.feature_weight, cfg.precision,
                      cfg.channels_last)
    regularizer = _Regularizer(var.x0, views, cfg)
    best, best_loss, best_it, best_obj = var.x0.clone(), math.inf, -1, math.inf
    val = _Validation(validation, cfg.clamps, best) if validation is not None else None
    hist = {"loss": [], "pixel": [], "feature": []}
    status, message = "done", ""
    t0 = time.perf_counter()
    it = 0
    for it in range(cfg.iterations):
        if aborted(abort):
            status, message = "stopped", "stopped by the abort flag"
            break
        maps = var.maps()
        if val is not None and it % cfg.validation_every == 0:
            if not val.check(it, maps) and cfg.patience and \
                    it - val.info["best_iteration"] >= cfg.patience:
                message = (f"stopped early at iteration {it}: the validation MSE was last "
                           f"better at iteration {val.info['best_iteration']}")
                break
        total, pixel, feature = loss_fn(render_views(maps, views, cfg.clamps), cfg.layer_weights)
        reg = regularizer(maps, pixel)
        total = total + reg
        stats = torch.cat([total, pixel, feature, reg]).detach().double().cpu().numpy()  # one sync
        if not np.isfinite(stats[0]):
            status = "nan"
            kept = val.info["best_iteration"] if val is not None else best_it
            message = (f"the loss became {stats[0]} at iteration {it}; kept the best "
                       f"maps (iteration {kept})")
            break
        p = float(stats[1])
        hist["loss"].append(float(stats[0]))
        hist["pixel"].append(p)
        hist["feature"].append(float(stats[2]))
        # the kept iterate: lowest pixel MSE plus the refinement's own terms (without them, the
        # pixel MSE alone); the feature term is left out, as it always was
        objective = cfg.pixel_weight * p + float(stats[3])
        if objective < best_obj:
            best_obj, best_loss, best_it = objective, p, it
            if val is None:
                best.copy_(maps.detach())
        opt.zero_grad(set_to_none=True)
        total.sum().backward()
        opt.step()
        var.project()
        if callback is not None and callback(it, {"stage": stage, "loss": [hist["loss"][-1]],
                                                  "pixel": [p], "best_loss": best_loss,
                                                  "iterations": cfg.iterations}):
            status, message = "stopped", "stopped by the callback"
            it += 1
            break
    else:
        it = cfg.iterations
        if val is not None and status == "done":   # the last iterate is a candidate too
            with torch.no_grad():
                val.check(it, var.maps())
    seconds = time.perf_counter() - t0
    ran = len(hist["loss"])
    if val is not None:
        # the kept maps are the validation's choice: report their own pixel MSE on the views
        best_it = val.info["best_iteration"]
        best_loss = hist["pixel"][best_it] if 0 <= best_it < ran else image_loss(
            best[0].cpu().numpy(), views, cfg.clamps)
    if status == "done" and not message:
        message = f"{ran} iterations, best pixel MSE {best_loss:.6g} at iteration {best_it}"
        if val is not None:
            message += f" (chosen by the validation views {', '.join(val.info['views'])})"
    return PixelFitResult(maps=best[0].cpu().numpy(), history=hist, best_loss=best_loss,
                          best_iteration=best_it, iterations=ran, seconds=seconds,
                          seconds_per_iteration=seconds / max(ran, 1), status=status,
                          message=message, validation=val.info if val is not None else None)


def _start_maps(init_maps, cfg: PixelFitConfig, views: Views, validation: Views | None):
    """The start ``[9, R, R]``: ``init_maps`` or :func:`pixel_start`, checked against the views."""
    res = views.resolution
    start = pixel_start(res, cfg.init, cfg.seed) if init_maps is None else \
        check_maps(init_maps).reshape(9, *np.shape(init_maps)[-2:])
    if start.shape[1:] != (res, res):
        raise MganError(f"per-pixel fit: the maps are {start.shape[2]}x{start.shape[1]} but the "
                        f"photos are {res}x{res}")
    if validation is not None and validation.resolution != res:
        raise MganError(f"per-pixel fit: the validation photos are {validation.resolution} px, "
                        f"the fitted ones {res} px")
    return start


class _MapVariable:
    """What a per-pixel fit optimizes: the maps ``x`` themselves (projected back into the clamps
    after every step), or with ``residual_scale`` > 1 a residual ``x`` that many times coarser,
    upsampled (bilinear) and added to the start maps ``x0``."""

    def __init__(self, start: torch.Tensor, clamps, scale: int):
        dev = start.device
        lo, hi = (torch.as_tensor(b, device=dev).reshape(1, 9, 1, 1) for b in clamps.bounds())
        self.lo, self.hi, self.scale = lo, hi, scale
        self.x0 = torch.maximum(torch.minimum(start, hi), lo)      # [1, 9, R, R]
        res = start.shape[-1]
        if scale == 1:
            self.x = self.x0.clone().requires_grad_(True)
        else:
            coarse = max(1, -(-res // scale))
            self.x = torch.zeros((1, 9, coarse, coarse), device=dev, requires_grad=True)

    def maps(self) -> torch.Tensor:
        """The current maps ``[1, 9, R, R]``."""
        if self.scale == 1:
            return self.x
        res = self.x0.shape[-1]
        up = torch.nn.functional.interpolate(self.x, size=(res, res), mode="bilinear",
                                             align_corners=False)
        return torch.maximum(torch.minimum(self.x0 + up, self.hi), self.lo)

    def project(self) -> None:
        """After a step: the maps back into the clamps (a residual is clamped in :meth:`maps`)."""
        if self.scale == 1:
            with torch.no_grad():
                self.x.copy_(torch.maximum(torch.minimum(self.x, self.hi), self.lo))


class _Regularizer:
    """The refinement's own terms: ``prior_weight`` times :func:`map_prior` (the mean squared
    change from the start, per map's factor), plus ``coverage_weight`` times
    :func:`coverage_prior` (per albedo group with ``coverage_groups`` > 1), plus
    ``seam_weight`` times :func:`wrap_steps`."""

    def __init__(self, x0: torch.Tensor, views: Views, cfg: PixelFitConfig):
        self.x0 = x0
        self.prior_w = float(cfg.prior_weight)
        self.prior_maps = cfg.prior_map_weights
        self.cover_w = float(cfg.coverage_weight)
        self.coverage = highlight_coverage(views, cfg.coverage_sigma) if self.cover_w > 0 else None
        self.groups = albedo_groups(x0, cfg.coverage_groups, cfg.seed) \
            if self.coverage is not None and cfg.coverage_groups > 1 else None
        self.seam_w = float(cfg.seam_weight)

    def __call__(self, maps: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
        reg = torch.zeros_like(pixel)
        if self.prior_w > 0:
            reg = reg + self.prior_w * map_prior(maps, self.x0, self.prior_maps)
        if self.coverage is not None:
            reg = reg + self.cover_w * coverage_prior(maps, self.coverage, self.groups)
        if self.seam_w > 0:
            reg = reg + self.seam_w * wrap_steps(maps)
        return reg


def map_prior(maps: torch.Tensor, start: torch.Tensor,
              factors: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)) -> torch.Tensor:
    """The refinement's pull toward ``start``: the mean over the 9 channels and the pixels of
    the squared change, each channel times its map's factor (albedo, normal, roughness,
    specular)."""
    d2 = (maps - start).square()
    if any(f != 1.0 for f in factors):
        w = torch.empty(9, dtype=maps.dtype, device=maps.device)
        for sl, factor in zip((ALBEDO, NORMAL, ROUGHNESS, SPECULAR), factors):
            w[sl] = factor
        d2 = d2 * w.reshape(1, 9, 1, 1)
    return d2.mean()


def wrap_steps(maps: torch.Tensor) -> torch.Tensor:
    """``[1]``: the squared steps across the wrap of maps ``[N, C, H, W]`` (last column to
    first, last row to first), summed and divided by the number of values, so that a weight
    acts on a border pixel as the pixel MSE does; 0 where the first and last lines are equal."""
    cols = (maps[..., :, 0] - maps[..., :, -1]).square().sum()
    rows = (maps[..., 0, :] - maps[..., -1, :]).square().sum()
    return ((cols + rows) / maps.numel()).reshape(1)


class _Validation:
    """The validation views of a refinement: their pixel MSE every few iterations; the maps of
    the lowest are copied into ``best``. ``info`` is :attr:`PixelFitResult.validation`."""

    def __init__(self, views: Views, clamps, best: torch.Tensor):
        self.views, self.clamps, self.best = views, clamps, best
        self.info = {"views": list(views.names), "history": [], "best_mse": math.inf,
                     "best_iteration": -1}

    def check(self, it: int, maps: torch.Tensor) -> bool:
        """Record the validation MSE of ``maps`` (after ``it`` steps); keep them if it is the
        lowest so far (returns True then)."""
        v = views_mse(maps.detach(), self.views, self.clamps)
        self.info["history"].append([it, v])
        self.info.setdefault("start_mse", v)
        if v < self.info["best_mse"]:
            self.info["best_mse"], self.info["best_iteration"] = v, it
            self.best.copy_(maps.detach())
            return True
        return False


def select_refinement(views: Views, start: np.ndarray, candidates: dict[str, PixelFitConfig],
                      holdback: int = -1, *, abort=None) -> tuple[str, dict]:
    """Choose a refinement by a fitted view held back: each candidate refines ``start`` on the
    other views, and the one whose maps render the held-back view best is chosen.

    On real photos the plain pixel-loss refinement overfits (the regularized one generalizes);
    on renders of known maps, with nothing outside the image model, the plain one is better.
    One held-back view tells them apart on both (models/default/README.md).

    Returns:
        ``(name, {"holdback": view name, "rmse": {name: RMSE of the held-back view}})``.
    """
    n = len(views)
    if n < 3:
        raise MganError(f"refinement selection needs at least 3 fitted views, found {n}")
    hb = holdback % n
    rest, val = views.subset([i for i in range(n) if i != hb]), views.subset([hb])
    scores = {}
    for name, cfg in candidates.items():
        r = fit_pixels(rest, cfg, None, start, abort=abort, stage=f"select-{name}")
        scores[name] = math.sqrt(image_loss(r.maps, val, cfg.clamps))
    chosen = min(scores, key=scores.get)
    return chosen, {"holdback": val.names[0] if val.names else str(hb), "rmse": scores,
                    "chosen": chosen}


def plain_refinement(regularized: PixelFitConfig) -> PixelFitConfig:
    """The refinement ``regularized`` without its prior and coverage terms: the pixel loss (and
    the wrap's term, ``seam_weight``, which is about tiling, not about generalizing)."""
    return dataclasses.replace(regularized, prior_weight=0.0, coverage_weight=0.0)


def choose_refinement(views: Views, start: np.ndarray, regularized: PixelFitConfig, *,
                      abort=None) -> tuple[PixelFitConfig, dict]:
    """``mgan-fit``'s refinement: ``regularized`` or the same without its prior and coverage
    terms (the plain pixel loss), chosen by :func:`select_refinement` on runs of a
    ``REFINE_SELECT_DIVISOR``-th of the iterations.

    Returns:
        ``(config, info)``: the chosen config at full length, and the choice (``select_refinement``'s
        info plus ``iterations`` and ``seconds``).
    """
    t0 = time.perf_counter()
    plain = plain_refinement(regularized)
    short = max(1, regularized.iterations // REFINE_SELECT_DIVISOR)
    chosen, info = select_refinement(
        views, start, {"regularized": dataclasses.replace(regularized, iterations=short),
                       "plain": dataclasses.replace(plain, iterations=short)}, abort=abort)
    info.update(iterations=short, seconds=time.perf_counter() - t0)
    return (regularized if chosen == "regularized" else plain), info
