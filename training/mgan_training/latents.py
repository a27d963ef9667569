"""The initial latents that training stores and fitting starts from: mean, low-roughness, embedding.

Training ends by storing two latents in the checkpoint (:func:`compute_initial_latents`); the
fit starts from them, or from :func:`mean_latent` where a checkpoint has none. Both sides take
the mean latent, the low-roughness target material and the latent record from here.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mgan_runtime.maps import encode

log = logging.getLogger(__name__)


@dataclass
class LatentCode:
    """One latent: W+ ``[1, num_ws, w_dim]`` and noise ``num_layers x [1, 1, r, r]`` (CPU float32)."""

    w_plus: torch.Tensor
    noise: list[torch.Tensor]
    name: str = ""

    def numpy(self) -> tuple[np.ndarray, list[np.ndarray]]:
        return (self.w_plus.detach().cpu().float().numpy(),
                [n.detach().cpu().float().numpy() for n in self.noise])

    def to_dict(self) -> dict:
        """The checkpoint's ``latents`` entry: ``{"w_plus": ..., "noise": [...]}``."""
        return {"w_plus": self.w_plus, "noise": list(self.noise)}


@torch.no_grad()
def mean_w(G: nn.Module, seed: int = 0, samples: int = 4096) -> torch.Tensor:
    """``G.w_avg`` ``[w_dim]``, or for an untrained generator (``w_avg`` all zero) the mean of
    ``mapping(z)`` over ``samples`` seeded draws (``samples=0``: ``w_avg`` as it is)."""
    w_avg = G.w_avg.detach().float()
    if samples == 0 or torch.count_nonzero(w_avg) > 0:
        return w_avg.cpu()
    dev = w_avg.device
    g = torch.Generator(device=dev).manual_seed(int(seed))
    z = torch.randn(samples, G.config.z_dim, generator=g, device=dev)
    log.info("the generator's w_avg is zero (untrained?): using the mean of %d mapped z", samples)
    return G.mapping(z).mean(0).float().cpu()


def mean_latent(G: nn.Module, seed: int = 0, samples: int = 4096) -> LatentCode:
    """The mean start: :func:`mean_w` in every W+ row, zero noise.

    The authors' [OLD] code started from their average latent with random N(0, 1) noise and
    the [NEW] code with zero noise; zero noise makes the start deterministic and lets the
    fitting add noise if it wants to.
    """
    cfg = G.config
    w = mean_w(G, seed, samples).reshape(1, 1, -1).repeat(1, cfg.num_ws, 1)
    return LatentCode(w, [torch.zeros(s) for s in cfg.noise_shapes], "mean")


def low_roughness_maps(resolution: int, albedo: float = 0.3, specular: float = 0.04,
                       roughness: float = 0.15) -> np.ndarray:
    """A constant glossy dielectric: grey linear albedo, grey F0, roughness rho, flat normal.

    Returns:
        float32 ``[9, R, R]`` in [-1, 1].
    """
    s = (resolution, resolution)
    return encode(np.full((3,) + s, albedo, np.float32), np.zeros((2,) + s, np.float32),
                    np.full((1,) + s, roughness, np.float32), np.full((3,) + s, specular, np.float32))


def embed_latent(
    G: nn.Module,
    target: torch.Tensor,
    steps: int = 300,
    lr: float = 0.02,
    noise_weight: float = 1e-3,
    device: torch.device | str = "cpu",
) -> tuple[dict, float]:
    """Embed known maps into W+ and noise by Adam on a map-space MSE, starting from ``w_avg``.

    This is the embedding that training stores in the checkpoint; the fit's evaluation
    embedding, chained over latent spaces, is ``mgan_training.fit.embed_maps``.

    Loss: ``mean((G.synthesis(w_plus, noise) - target)²) + noise_weight · mean(noise²)``, the
    learning rate ramped down with a cosine over the last three quarters of the steps.

    Args:
        G: the generator (its weights are not changed).
        target: ``[1, 9, R, R]`` maps in [-1, 1].
        steps: Adam iterations.
        lr: Adam learning rate.
        noise_weight: weight of the L2 pull of the noise towards 0.
        device: where to optimize.

    Returns:
        ``({"w_plus": [1, num_ws, w_dim], "noise": [num_layers x [1, 1, r, r]]}, final map MSE)``.
    """
    cfg = G.config
    G = G.to(device)
    target = target.to(device=device, dtype=torch.float32).reshape(
        1, cfg.img_channels, cfg.resolution, cfg.resolution)
    w = G.w_avg.detach().float().reshape(1, 1, -1).repeat(1, cfg.num_ws, 1).clone()
    w.requires_grad_(True)
    noise = [n.requires_grad_(True) for n in G.make_noise(1, "zero", device=device)]
    opt = torch.optim.Adam([w] + noise, lr=lr, betas=(0.9, 0.999))
    req = [p.requires_grad for p in G.parameters()]
    G.requires_grad_(False)
    mse = float("nan")
    try:
        for i in range(steps):
            t = i / max(steps - 1, 1)
            scale = 1.0 if t < 0.25 else 0.5 * (1 + math.cos(math.pi * (t - 0.25) / 0.75))
            for gr in opt.param_groups:
                gr["lr"] = lr * max(scale, 0.02)
            maps = G.synthesis(w, noise)
            err = (maps - target).square().mean()
            loss = err + noise_weight * sum(n.square().mean() for n in noise) / len(noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            mse = float(err.detach())
    finally:
        for p, r in zip(G.parameters(), req):
            p.requires_grad_(r)
    return {"w_plus": w.detach().cpu(), "noise": [n.detach().cpu() for n in noise]}, mse


def compute_initial_latents(
    G_ema: nn.Module,
    steps: int = 300,
    device: torch.device | str = "cpu",
    albedo: float = 0.3,
    specular: float = 0.04,
    roughness: float = 0.15,
) -> dict:
    """The two initial latents of the paper, in the checkpoint's ``latents`` structure.

    * ``mean``: :func:`mean_latent` (``w_avg`` in every row, as it is; zero noise);
    * ``low_roughness``: a constant glossy dielectric (:func:`low_roughness_maps`) embedded
      by :func:`embed_latent` from the mean latent, W+ and noise together. The authors' README
      recommends this start for specular materials whose highlights would otherwise be baked
      into the roughness.

    Args:
        G_ema: the trained (EMA) generator.
        steps: Adam steps of the embedding (0: only ``mean``).
        device: where to optimize.
        albedo, specular, roughness: the constant material (linear values).

    Returns:
        ``{"mean": {"w_plus", "noise"}, "low_roughness": {...}}``, CPU float32 tensors with
        batch 1.
    """
    out = {"mean": mean_latent(G_ema, samples=0).to_dict()}
    if steps > 0:
        target = torch.from_numpy(low_roughness_maps(G_ema.config.resolution, albedo, specular,
                                                     roughness))[None]
        t0 = time.perf_counter()
        lat, mse = embed_latent(G_ema, target, steps=steps, device=device)
        out["low_roughness"] = lat
        log.info("low-roughness latent: map MSE %.4g after %d steps (%.1f s)", mse, steps,
                 time.perf_counter() - t0)
    return out
