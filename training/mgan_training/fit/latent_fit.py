"""Fitting a latent to photos: the starts, the precision probe, fit_latent and resume checks."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from mgan_runtime.errors import MganError, ModelError

from ..device import (
    model_copy,
    precision_dtype,
)
from ..latents import LatentCode, low_roughness_maps, mean_latent
from ..render import clamp_maps
from .config import INITS, Callback, EmbedConfig, FitConfig, FitResult, FitState, Views
from .embed import embed_maps
from .engine import (
    FrozenModule,
    LatentRows,
    decode_latent,
    fit_state_of,
    generator_copy,
    optimize,
    rows_from_state,
    synthesize,
)
from .loss import FitLoss, coverage_prior, highlight_coverage, noise_regularization, render_views
from .optim import choose_start, layer_weights_of

log = logging.getLogger(__name__)


def precision_probe(G: nn.Module, extractor: nn.Module | None, device: torch.device, *,
                    channels_last: bool = True, views: int = 2, repeats: int = 2):
    """A function ``probe(precision) -> seconds`` that times what dominates a fit iteration: the
    generator and the feature network, forward and backward to W+, at batch 1 and ``views``
    images (best of ``repeats`` after one untimed call). Nothing is computed until the probe
    is called (``choose_precision`` calls it only where bf16 is native)."""
    start = {}

    def probe(precision: str) -> float:
        if not start:
            start["code"] = mean_latent(G)
            start["noise"] = [n.to(device) for n in start["code"].noise]
        code, noise = start["code"], start["noise"]
        Gx = generator_copy(G, precision, channels_last)
        Ex = model_copy(extractor, precision, channels_last) if extractor is not None else None
        best = math.inf
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            w = code.w_plus.to(device).requires_grad_(True)
            img = (synthesize(Gx, w, noise, False)[:, :3].clamp(-1, 1) + 1) * 0.5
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
    objective = _objective(G, views, cfg, extractor)
    rows, start_it, stage, selection = _start_rows(G, cfg, device, starts, resume)
    n_sel = min(cfg.select_iterations, cfg.iterations)
    box = {"rows": rows, "stage": stage, "it": start_it, "selection": selection}

    def snapshot():
        return fit_state_of(box["rows"], box["it"], box["stage"], box["selection"], cfg.to_dict())

    def cb(it, info):
        box["it"] = it + 1
        return callback(it, info) if callback is not None else None

    common = dict(strategy=cfg.strategy, latent_steps=cfg.latent_steps, noise_steps=cfg.noise_steps,
                  callback=cb, abort=abort, snapshot=snapshot)
    t0 = time.perf_counter()
    batched = cfg.batch_starts if cfg.batch_starts is not None else device.type == "cuda"
    status, it, message = "done", start_it, ""
    with FrozenModule(G):
        if stage == "select":
            status, it, batched, message = optimize(rows, objective, it, n_sel, stage="select",
                                                    batched=batched, **common)
            box["it"] = it
            if status == "done":
                rows, selection = _select_start(rows, cfg, n_sel, batched)
                stage = "fit"
                box.update(rows=rows, stage=stage, selection=selection)
        if status == "done" and stage == "fit":
            status, it, _, message = optimize(rows, objective, it, cfg.iterations, stage="fit",
                                              batched=True, **common)
            box["it"] = it
    seconds = time.perf_counter() - t0
    return _result(G, rows, cfg, status, message, it, it - start_it, seconds, stage, selection)


def _objective(G: nn.Module, views: Views, cfg: FitConfig, extractor: nn.Module | None):
    """``objective(w_plus, noise, phase, iteration) -> (total, pixel, feature)`` of the fit."""
    loss_fn = FitLoss(views, extractor, cfg.pixel_weight, cfg.feature_weight, cfg.precision,
                      cfg.channels_last, feature_views=cfg.feature_views)
    Gx = generator_copy(G, cfg.precision, cfg.channels_last)
    coverage = highlight_coverage(views, cfg.coverage_sigma) if cfg.coverage_weight > 0 else None

    def objective(w_plus, noise, phase, it):
        maps = synthesize(Gx, w_plus, noise, cfg.fused_modconv)
        total, pixel, feature = loss_fn(render_views(maps, views, cfg.clamps),
                                        layer_weights_of(cfg, phase), it)
        if coverage is not None:
            total = total + cfg.coverage_weight * coverage_prior(clamp_maps(maps, cfg.clamps),
                                                                 coverage)
        if cfg.noise_weight > 0:
            total = total + cfg.noise_weight * noise_regularization(noise)
        return total, pixel, feature

    return objective


def _start_rows(G: nn.Module, cfg: FitConfig, device, starts, resume: FitState | None):
    """``(rows, first iteration, stage, selection)``: of a resumed state, or of the starts."""
    if resume is not None:
        check_resume(resume, cfg)
        rows = rows_from_state(resume, cfg, device)
        return rows, resume.iteration, resume.stage, dict(resume.selection)
    if starts is None:
        names = INITS[1:] if cfg.init == "auto" else (cfg.init,)
        starts = initial_latents(G, None, names=names, seed=cfg.seed)
    if not starts:
        raise MganError("fit_latent: no starting latent")
    names = list(starts)
    rows = LatentRows(names, torch.cat([starts[n].w_plus for n in names]),
                      [torch.cat(z) for z in zip(*(starts[n].noise for n in names))],
                      optimizer=cfg.optimizer, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps,
                      device=device)
    return rows, 0, "select" if len(names) > 1 else "fit", {}


def _select_start(rows: LatentRows, cfg: FitConfig, n_sel: int, batched: bool):
    """After the warm-up: the row of the chosen start (:func:`choose_start`) and the choice."""
    chosen, scores = choose_start({n: h["pixel"] for n, h in zip(rows.names, rows.history)},
                                  cfg.select_window)
    selection = {"iterations": n_sel, "window": cfg.select_window,
                 "smoothed_pixel_mse": scores, "chosen": chosen,
                 "batched": bool(batched and rows.size > 1)}
    log.info("start selection after %d iterations: %s -> %s", n_sel,
             ", ".join(f"{k} {v:.5g}" for k, v in scores.items()), chosen)
    return rows.select(rows.names.index(chosen)), selection


def _result(G, rows: LatentRows, cfg: FitConfig, status, message, it, ran, seconds, stage,
            selection) -> FitResult:
    # the row to report: the chosen one, or (stopped during the warm-up) the best so far
    k = int(np.argmin(rows.best_loss)) if rows.size > 1 else 0
    if not math.isfinite(rows.best_loss[k]):  # nothing evaluated: the start itself
        code = LatentCode(rows.w_plus()[k:k + 1].detach().cpu().clone(),
                          [n[k:k + 1].detach().cpu().clone() for n in rows.noise], rows.names[k])
    else:
        code = rows.best_code(k)
    maps = decode_latent(G, code, cfg.clamps, cfg.fused_modconv)
    state = fit_state_of(rows, it, stage, selection, cfg.to_dict())
    if status == "done":
        message = (f"{it} iterations, best pixel MSE {rows.best_loss[k]:.6g} at iteration "
                   f"{rows.best_it[k]}")
    log.info("fit_latent: %s (%.1f s, %.3f s/iteration)", message, seconds, seconds / max(ran, 1))
    return FitResult(latent=code, maps=maps, history=rows.history[k], best_loss=rows.best_loss[k],
                     best_iteration=rows.best_it[k], start=rows.names[k], selection=selection,
                     iterations=it, seconds=seconds, seconds_per_iteration=seconds / max(ran, 1),
                     status=status, message=message, state=state)


_PERF_FIELDS = ("iterations", "precision", "fused_modconv", "channels_last", "batch_starts")


def check_resume(state: FitState, config: FitConfig) -> None:
    """Refuse (:class:`MganError`) to resume ``state`` with a ``config`` that differs from its
    own in anything but the iterations and the performance fields; a field added after the
    state was saved counts as its default."""
    mine = config.to_dict()
    # a field added after the state was saved counts as its default (older states resume)
    defaults = FitConfig().to_dict()
    theirs = {k: state.config.get(k, defaults.get(k)) for k in mine}
    diff = [k for k in mine if k not in _PERF_FIELDS and theirs.get(k) != mine[k]]
    if diff:
        k = diff[0]
        raise MganError(f"cannot resume: the saved run used {k}={theirs.get(k)!r}, this one "
                        f"{k}={mine[k]!r} (use the same settings, or start over)")
    if state.stage not in ("select", "fit"):
        raise MganError(f"cannot resume: unknown stage {state.stage!r}")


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
