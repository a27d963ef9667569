"""The latent optimization loop that the fit and the embedding share: rows of latents, steps, snapshots."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from mgan_runtime.latent import noise_name
from mgan_runtime.maps import PAPER_CLAMPS, Clamps

from ..device import model_copy
from ..latents import LatentCode
from ..networks import precompute_weights
from ..render import clamp_maps
from .config import FitConfig, FitState
from .optim import SignAdam, make_optimizer, phase_of

log = logging.getLogger(__name__)


def aborted(abort) -> bool:
    """Is the abort flag set? ``abort``: None, a ``threading.Event`` or a callable."""
    if abort is None:
        return False
    if hasattr(abort, "is_set"):
        return bool(abort.is_set())
    return bool(abort())


class FrozenModule:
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


def float_tensor(x, device) -> torch.Tensor:
    """``x`` (an array or a tensor) as a float32 tensor on ``device``."""
    return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)


class LatentRows:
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

    def select(self, k: int) -> LatentRows:
        """A one-row copy of row ``k`` with its optimizer state, bests and history."""
        new = LatentRows.__new__(LatentRows)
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


def fit_state_of(rows: LatentRows, iteration, stage, selection, config) -> FitState:
    """A :class:`FitState` snapshot (numpy copies) of ``rows`` before ``iteration``."""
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


def rows_from_state(state: FitState, config: FitConfig, device) -> LatentRows:
    """The :class:`LatentRows` of a :class:`FitState` (its optimizer state, bests, histories)."""
    rows = LatentRows(state.rows, float_tensor(state.w_plus, device),
                      [float_tensor(n, device) for n in state.noise], optimizer=config.optimizer,
                      lr=config.lr, betas=config.betas, eps=config.eps, device=device)
    rows.load_optimizer_state(state.optimizer)
    with torch.no_grad():
        rows.best_w.copy_(float_tensor(state.best_w_plus, device))
        for b, n in zip(rows.best_noise, state.best_noise):
            b.copy_(float_tensor(n, device))
    rows.best_loss = [float(x) for x in state.best_loss]
    rows.best_it = [int(x) for x in state.best_iteration]
    rows.history = [{k: list(v) for k, v in h.items()} for h in state.history]
    return rows


def _is_oom(exc: BaseException) -> bool:
    return isinstance(exc, torch.OutOfMemoryError) or "out of memory" in str(exc).lower()


def optimize(rows: LatentRows, objective, start: int, stop: int, *, strategy, latent_steps,
              noise_steps, stage, batched, callback, abort, snapshot, train_noise=True):
    """Run iterations ``start … stop-1`` of ``objective(w_plus, noise, phase, iteration)``
    (returning ``(total, pixel, feature)``, each ``[S]``) on ``rows``: one optimizer step each,
    the bests and histories recorded, ``callback(iteration, info)`` after each.

    Returns:
        ``(status, next_iteration, batched, message)``; status "done", "stopped" or "nan".
    """
    it = start
    while it < stop:
        if aborted(abort):
            return "stopped", it, batched, "stopped by the abort flag"
        phase = phase_of(strategy, it, latent_steps, noise_steps)
        rows.set_phase(phase, train_noise)
        rows.opt.zero_grad(set_to_none=True)
        try:
            if batched or rows.size == 1:
                total, pixel, feature = objective(rows.w_plus(), rows.noise_rows(), phase, it)
                # one host synchronization per iteration: the finite check and the records
                stats = torch.stack([total, pixel, feature]).detach().double().cpu().numpy()
                if not np.isfinite(stats[0]).all():
                    return "nan", it, batched, _nan_message(it, stats[0], rows)
                total.sum().backward()
            else:
                parts = []
                for s in range(rows.size):
                    sl = slice(s, s + 1)
                    t_s, p_s, f_s = objective(rows.w_plus(sl), rows.noise_rows(sl), phase, it)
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


def generator_copy(G: nn.Module, precision: str, channels_last: bool) -> nn.Module:
    """The generator to evaluate during a fit: :func:`model_copy` (bf16 and/or channels_last),
    with its weight-only terms computed once when it is a copy (``precompute_weights``)."""
    Gx = model_copy(G, precision, channels_last)
    return precompute_weights(Gx) if Gx is not G else Gx


def synthesize(G, w_plus, noise, fused):
    """The maps of ``w_plus [S, num_ws, w_dim]`` (float32). Several rows on a CPU copy with the
    one-sample path (:func:`generator_copy`) are synthesized one at a time: that path is faster
    than the general form at batch S, and the rest of the loss still sees the batch."""
    dt = next(G.parameters()).dtype
    if (w_plus.shape[0] > 1 and not fused and w_plus.device.type == "cpu"
            and G.synthesis.layers[0].one_sample_ready):
        return torch.cat([synthesize(G, w_plus[s:s + 1], [n[s:s + 1] if n.shape[0] > 1 else n
                                                      for n in noise], fused)
                          for s in range(w_plus.shape[0])])
    maps = G.synthesis(w_plus.to(dt), [n.to(dt) for n in noise], fused_modconv=fused)
    return maps.float()


@torch.no_grad()
def decode_latent(G: nn.Module, latent: LatentCode, clamps: Clamps = PAPER_CLAMPS,
                  fused_modconv: bool = False) -> np.ndarray:
    """The clamped maps ``[9, R, R]`` of a latent (float32)."""
    dev = next(G.parameters()).device
    maps = G.synthesis(latent.w_plus.to(dev), [n.to(dev) for n in latent.noise],
                       fused_modconv=fused_modconv).float()
    return clamp_maps(maps, clamps)[0].cpu().numpy()
