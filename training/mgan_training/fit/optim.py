"""Optimizers and schedules of the fit: SignAdam, strategy phases, layer weights, the start choice."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from mgan_runtime.errors import MganError

from .config import OPTIMIZERS, FitConfig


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
