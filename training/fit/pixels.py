"""The per-pixel baseline: start maps and the direct optimization of the maps."""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch import nn

from mgan_runtime import maps as M
from mgan_runtime.errors import MganError

from .config import Callback, PixelFitConfig, PixelFitResult, Views
from .engine import _aborted, _t
from .loss import FitLoss, render_views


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
