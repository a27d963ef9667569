"""Map-space refinement with numpy and scipy: the post-refinement of the paper without torch.

Minimizes, over the maps t (box-bounded by the clamps),

    E(t) = mean_v,c,p (render(t)_v - photo_v)^2  +  prior_weight * mean (t - t_prior)^2

with L-BFGS-B, using the analytic vector-Jacobian product of :mod:`mgan_runtime.render`. The
prior term keeps the maps near the generator's (the latent fit), so that the refinement adds
detail the generator could not express instead of overfitting noise.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

from .capture import Capture
from .errors import MganError
from .maps import PAPER_CLAMPS, Clamps, check_maps
from .render import flash_geometry, render_flash, render_flash_vjp

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine_maps`."""

    iterations: int = 100             # L-BFGS-B iterations
    prior_weight: float = 0.1         # weight of mean (t - t_prior)^2 against the image term
    clamps: Clamps = PAPER_CLAMPS  # box bounds of the variables
    history: int = 10                 # L-BFGS memory (maxcor)


@dataclass
class RefineResult:
    maps: np.ndarray                  # [9, H, W] refined maps
    loss_history: list = field(default_factory=list)   # E per iteration
    fit_rmse_before: float = 0.0      # image RMSE on the fitted views, before / after
    fit_rmse_after: float = 0.0
    holdout_rmse_before: float | None = None
    holdout_rmse_after: float | None = None
    iterations: int = 0
    seconds: float = 0.0
    message: str = ""


def _image_rmse(maps, cap: Capture, clamps) -> float:
    r = render_flash(maps, cap.camera_pos, cap.light_pos, cap.light_power, cap.image_size,
                     clamps=clamps)
    return float(np.sqrt(np.mean((r - cap.images) ** 2)))


def refine_maps(maps: np.ndarray, capture: Capture, *, prior: np.ndarray | None = None,
                config: RefineConfig = RefineConfig(), holdout: Capture | None = None,
                callback: Callable[[int, float], None] | None = None) -> RefineResult:
    """Refine maps against the photos of a capture.

    Args:
        maps: ``[9, H, W]`` starting maps (H, W = the capture's resolution).
        capture: the views to fit.
        prior: ``[9, H, W]`` maps to stay near (default: the starting maps).
        config: iterations, prior weight, clamps.
        holdout: views to evaluate (not fitted), reported before and after.
        callback: called as ``callback(iteration, loss)``; raising StopIteration stops early.

    Returns:
        :class:`RefineResult`.
    """
    if not (np.isfinite(config.prior_weight) and config.prior_weight >= 0):
        raise MganError(f"refine: prior weight must be >= 0, found {config.prior_weight}")
    maps = check_maps(maps).astype(np.float32)
    if maps.ndim == 4:
        maps = maps[0]
    if maps.shape[1:] != capture.images.shape[2:]:
        raise MganError(f"refine: maps are {maps.shape[2]}x{maps.shape[1]} but the capture "
                        f"images are {capture.images.shape[3]}x{capture.images.shape[2]}")
    prior = maps.copy() if prior is None else check_maps(prior).reshape(maps.shape)
    clamps = config.clamps
    lo, hi = clamps.bounds()
    shape = maps.shape
    npix = capture.images.size
    photos = capture.images
    bounds = np.stack([np.broadcast_to(lo[:, None, None], shape).ravel(),
                       np.broadcast_to(hi[:, None, None], shape).ravel()], 1).astype(np.float64)
    x0 = np.clip(maps, lo[:, None, None], hi[:, None, None]).ravel().astype(np.float64)
    w_prior = float(config.prior_weight)
    history: list[float] = []
    geo = flash_geometry(capture.camera_pos, capture.light_pos, capture.image_size, *shape[1:])

    def fun(x):
        t = x.astype(np.float32).reshape(1, *shape)
        # one render: the VJP asks for d(loss)/d(image) once it has the image
        img, g = render_flash_vjp(t, capture.camera_pos, capture.light_pos,
                                  capture.light_power, capture.image_size,
                                  lambda im: (2.0 / npix) * (im - photos), clamps=clamps,
                                  geometry=geo)
        diff = img - photos
        d = t[0] - prior
        loss = float(np.mean(diff.astype(np.float64) ** 2) + w_prior * np.mean(d * d))
        grad = g[0] + (2.0 * w_prior / d.size) * d
        last[0], last[1] = x.copy(), loss
        return loss, grad.ravel().astype(np.float64)

    it = [0]
    last = [None, None]      # the latest evaluated point and its loss (no re-evaluation)
    best = [x0, np.inf]      # the best accepted iterate, kept when the run is interrupted

    def cb(xk):
        it[0] += 1
        loss = last[1] if last[0] is not None and np.array_equal(last[0], xk) \
            else fun(xk)[0]
        history.append(loss)
        if loss < best[1]:
            best[0], best[1] = xk.copy(), loss
        if callback is not None:
            callback(it[0], loss)

    before = _image_rmse(maps, capture, clamps)
    hold_before = _image_rmse(maps, holdout, clamps) if holdout is not None else None
    t0 = time.perf_counter()
    # a callback raising StopIteration ends the run with the current point (scipy >= 1.11);
    # Ctrl-C keeps the best iterate so far
    try:
        res = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                                      callback=cb, options={"maxiter": int(config.iterations),
                                                            "maxcor": int(config.history)})
        message, x = str(res.message), res.x
    except KeyboardInterrupt:
        message, x = "interrupted: the best iterate so far is kept", best[0]
    out = x.astype(np.float32).reshape(shape)
    result = RefineResult(
        maps=out, loss_history=history, fit_rmse_before=before,
        fit_rmse_after=_image_rmse(out, capture, clamps),
        holdout_rmse_before=hold_before,
        holdout_rmse_after=_image_rmse(out, holdout, clamps) if holdout is not None else None,
        iterations=it[0], seconds=time.perf_counter() - t0, message=message)
    log.info("refine: %d iterations, fit RMSE %.4f -> %.4f (%s)", result.iterations, before,
             result.fit_rmse_after, message)
    return result
