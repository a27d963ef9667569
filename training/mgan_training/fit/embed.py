"""Embedding known maps into the generator's latent spaces (w, w+, w+n), chained."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch
from torch import nn

from mgan_runtime.errors import MganError
from mgan_runtime.maps import check_maps

from ..latents import LatentCode, mean_latent
from ..render import clamp_maps
from .config import Callback, EmbedConfig, EmbedResult
from .engine import (
    FrozenModule,
    LatentRows,
    decode_latent,
    float_tensor,
    generator_copy,
    optimize,
    synthesize,
)
from .loss import map_images, map_rmse

log = logging.getLogger(__name__)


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
    target_np = check_maps(maps).reshape(9, *np.shape(maps)[-2:])
    if target_np.shape[1:] != (res, res):
        raise MganError(f"embed: the maps are {target_np.shape[2]}x{target_np.shape[1]} but the "
                        f"generator makes {res}x{res} (resize them first)")
    target = clamp_maps(float_tensor(target_np, dev)[None], cfg.clamps)
    target_imgs = [x.detach() for x in map_images(target)]
    code = start or mean_latent(G, cfg.seed)
    Gx = generator_copy(G, cfg.precision, cfg.channels_last)
    results = []
    with FrozenModule(G):
        for space in cfg.spaces:
            t0 = time.perf_counter()
            rows = LatentRows([space], code.w_plus.to(dev), [n.to(dev) for n in code.noise],
                               optimizer=cfg.optimizer, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8,
                               device=dev, space="w" if space == "w" else "w+")
            if space == "w":
                # broadcast the mean of the rows (a W+ start is not in W)
                with torch.no_grad():
                    rows.w.copy_(code.w_plus.to(dev).mean(1, keepdim=True))

            def objective(w_plus, noise, phase, it):
                m = clamp_maps(synthesize(Gx, w_plus, noise, cfg.fused_modconv), cfg.clamps)
                err = sum((a - b).square().mean(dim=(1, 2, 3))
                          for a, b in zip(map_images(m), target_imgs)) / 4
                return err, err, torch.zeros_like(err)

            strategy = cfg.strategy if space == "w+n" else 1

            def cb(it, info, _space=space):
                if callback is not None:
                    return callback(it, dict(info, stage=f"embed-{_space}"))
                return None

            status, it, _, message = optimize(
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
