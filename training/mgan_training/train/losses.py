"""What a training step computes: GAN losses, R1 and path-length penalties, style mixing, EMA, RNG streams."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from mgan_runtime.errors import ModelError


def g_loss_nonsat(fake_logits: torch.Tensor) -> torch.Tensor:
    """Non-saturating generator loss ``mean(softplus(-D(G(z))))``.

    Args:
        fake_logits: ``[N, 1]`` discriminator logits of generated maps.

    Returns:
        Scalar loss.
    """
    return functional.softplus(-fake_logits.float()).mean()


def d_loss_logistic(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """Logistic discriminator loss ``mean(softplus(D(fake))) + mean(softplus(-D(real)))``.

    Args:
        real_logits: ``[N, 1]`` logits of real maps.
        fake_logits: ``[M, 1]`` logits of generated maps.

    Returns:
        Scalar loss.
    """
    return functional.softplus(fake_logits.float()).mean() + functional.softplus(-real_logits.float()).mean()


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


def seed_of(*keys: int) -> int:
    """A 64-bit seed from a tuple of non-negative ints (numpy's SeedSequence)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1, np.uint64)[0])


def torch_rng(device: torch.device | str, *keys: int) -> torch.Generator:
    """A torch.Generator on ``device`` seeded from a tuple of non-negative ints (counter-based)."""
    g = torch.Generator(device=device)
    g.manual_seed(seed_of(*keys))
    return g
