"""The Trainer: networks, optimizers, the training loop, checkpoints and resume."""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from mgan_runtime.errors import CheckpointError, DataError, MganError, ModelError

from .. import checkpoint as ckpt_io
from ..discriminator import Discriminator
from ..latents import compute_initial_latents, mean_latent
from ..networks import (
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
)
from . import losses
from .config import (
    TRAINING_STATE_VERSION,
    TrainConfig,
)
from .dataset import batch_iterator
from .distributed import DistInfo, all_reduce_mean, broadcast_module, check_consistency
from .outputs import (
    append_jsonl,
    kimg_tag,
    make_noise_cpu,
    peak_rss_gb,
    status_line,
    truncate_stats,
    write_sheet,
)

log = logging.getLogger(__name__)

# Phase ids of the counter-based random streams.
_PHASE_G_MAIN, _PHASE_G_REG, _PHASE_D_MAIN, _STREAM_SAMPLES = 0, 1, 2, 3


def sample_latents(config: GeneratorConfig, seed: int, num_samples: int) -> dict:
    """The fixed latents of a run's sample grids, from its seed: z ``[S, z_dim]`` and noise
    (the same for every sheet of the run, and for its checkpoints' sheets afterwards)."""
    g = losses.torch_rng("cpu", seed, _STREAM_SAMPLES)
    z = torch.randn(num_samples, config.z_dim, generator=g)
    return {"z": z, "noise": make_noise_cpu(config, num_samples, g)}


@torch.no_grad()
def sample_maps(G: nn.Module, latents: dict, device: torch.device | str = "cpu") -> torch.Tensor:
    """The maps of ``G`` (mapping and synthesis) at :func:`sample_latents`, ``[S, 9, R, R]``
    on the CPU, one sample at a time."""
    out = []
    for i in range(latents["z"].shape[0]):
        z = latents["z"][i:i + 1].to(device)
        noise = [n[i:i + 1].to(device) for n in latents["noise"]]
        out.append(G(z, noise).float().cpu())
    return torch.cat(out)


@dataclass(frozen=True)
class TrainResult:
    """What :meth:`Trainer.train` did."""

    run_dir: str | None                    # folder written (None without one)
    cur_nimg: int                          # images shown at the end
    kimg: float                            # cur_nimg / 1000
    steps: int                             # steps done in total (all sessions)
    aborted: bool                          # stopped by abort_fn before kimg was reached
    checkpoint: str | None                 # last checkpoint written
    seconds: float                         # training time of this session


class Trainer:
    """StyleGAN2 training state and step.

    Holds ``G``, ``G_ema``, ``D``, their optimizers, the path-length mean and the counters.
    :meth:`step` runs one iteration (G main, G path-length when due, D main, D R1 when due, EMA)
    on a real batch; :meth:`train` runs the loop with ticks, files and checkpoints.

    Args:
        G_config, D_config: architectures (resolutions and channels must agree).
        config: :class:`TrainConfig`.
        device: torch device.
        dist_info: this process's place in a distributed run.
    """

    def __init__(self, G_config: GeneratorConfig, D_config: DiscriminatorConfig,
                 config: TrainConfig, device: torch.device | str = "cpu",
                 dist_info: DistInfo = DistInfo()):
        if G_config.resolution != D_config.resolution or G_config.img_channels != D_config.img_channels:
            raise ModelError(f"G makes {G_config.img_channels}x{G_config.resolution}² maps but D reads "
                             f"{D_config.img_channels}x{D_config.resolution}²")
        self.config = config
        self.dist = dist_info
        self.device = torch.device(device)
        if config.batch % dist_info.world_size:
            raise MganError(f"batch {config.batch} is not divisible by the "
                            f"{dist_info.world_size} processes")
        self.batch_per_rank = config.batch // dist_info.world_size
        g = min(D_config.mbstd_group_size, self.batch_per_rank)
        if self.batch_per_rank % g:
            raise MganError(f"the per-process batch {self.batch_per_rank} is not divisible by the "
                            f"minibatch-std group size {g}")
        self.pl_batch = max(1, self.batch_per_rank // config.pl_batch_shrink)
        # Same weights on every rank: the init draws from the seed (and rank 0 broadcasts).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(losses.seed_of(config.seed, 101))
            self.G = Generator(G_config)
            self.D = Discriminator(D_config)
            self.G_ema = Generator(G_config)
        self.G.to(self.device).train()
        self.D.to(self.device).train()
        self.G_ema.to(self.device).eval().requires_grad_(False)
        self.G_ema.load_state_dict(self.G.state_dict())
        if config.channels_last:
            for m in (self.G, self.D, self.G_ema):
                m.to(memory_format=torch.channels_last)
        lr_g, betas_g = losses.lazy_adam_params(config.lr_g, config.betas, config.pl_interval)
        lr_d, betas_d = losses.lazy_adam_params(config.lr_d, config.betas, config.r1_interval)
        self.G_opt = torch.optim.Adam(self.G.parameters(), lr=lr_g, betas=betas_g, eps=config.adam_eps)
        self.D_opt = torch.optim.Adam(self.D.parameters(), lr=lr_d, betas=betas_d, eps=config.adam_eps)
        self.pl_mean = torch.zeros([], device=self.device)
        self.cur_nimg = 0
        self.batch_idx = 0
        self.cur_tick = 0
        self.train_seconds = 0.0
        broadcast_module(self.G, dist_info)
        broadcast_module(self.D, dist_info)
        broadcast_module(self.G_ema, dist_info)

    # -- state ----------------------------------------------------------------------------

    def training_state(self) -> dict:
        """Counters and running values for an exact resume (plain types)."""
        return {
            "version": TRAINING_STATE_VERSION,
            "cur_nimg": int(self.cur_nimg),
            "batch_idx": int(self.batch_idx),
            "cur_tick": int(self.cur_tick),
            "pl_mean": self.pl_mean.detach().float().cpu().reshape([]),
            "train_seconds": float(self.train_seconds),
            "seed": int(self.config.seed),
            "batch": int(self.config.batch),
            "world_size": int(self.dist.world_size),
        }

    def checkpoint(self, training_options: Mapping | None = None, latents: Mapping | None = None) -> dict:
        """The checkpoint dict (``mgan_training.checkpoint`` format plus ``training_state``)."""
        ck = ckpt_io.build_checkpoint(
            G=self.G, G_ema=self.G_ema, D=self.D, G_opt=self.G_opt, D_opt=self.D_opt,
            kimg=self.cur_nimg / 1000.0, training_options=dict(training_options or {}),
            latents=latents if latents is not None
            else {"mean": mean_latent(self.G_ema, samples=0).to_dict()})
        ck["training_state"] = self.training_state()
        return ck

    def load_checkpoint(self, ck: Mapping, source: str = "checkpoint") -> None:
        """Restore networks, optimizers and counters from a :func:`checkpoint.load_checkpoint` dict.

        Raises:
            CheckpointError: another architecture, no discriminator or optimizer states.
        """
        if not self.G.config.same_weights(ck["G_config"]):
            raise CheckpointError(f"{source}: the checkpoint's generator ({ck['G_config'].summary()}) "
                                  f"is of another architecture than the requested one "
                                  f"({self.G.config.summary()})")
        if ck.get("D_config") != self.D.config or ck.get("D") is None:
            raise CheckpointError(f"{source}: holds no discriminator of the requested architecture "
                                  f"(an inference-only or foreign checkpoint cannot be resumed)")
        if ck.get("G") is None or ck.get("G_ema") is None:
            raise CheckpointError(f"{source}: holds no G/G_ema weights")
        self.G.load_state_dict(ck["G"], strict=True)
        self.G_ema.load_state_dict(ck["G_ema"], strict=True)
        self.D.load_state_dict(ck["D"], strict=True)
        try:
            if ck.get("G_opt") is not None:
                self.G_opt.load_state_dict(ck["G_opt"])
            if ck.get("D_opt") is not None:
                self.D_opt.load_state_dict(ck["D_opt"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise CheckpointError(f"{source}: optimizer state does not fit the networks: {e}") from None
        if ck.get("G_opt") is None or ck.get("D_opt") is None:
            log.warning("%s: no optimizer state; Adam starts afresh", source)
        # Adam keeps the lr in its state dict: use the configured (possibly changed) one.
        cfg_t = self.config
        lr_g, betas_g = losses.lazy_adam_params(cfg_t.lr_g, cfg_t.betas, cfg_t.pl_interval)
        lr_d, betas_d = losses.lazy_adam_params(cfg_t.lr_d, cfg_t.betas, cfg_t.r1_interval)
        for opt, lr, betas in ((self.G_opt, lr_g, betas_g), (self.D_opt, lr_d, betas_d)):
            for gr in opt.param_groups:
                gr["lr"], gr["betas"] = lr, betas
        st = ck.get("training_state")
        if isinstance(st, Mapping):
            self.cur_nimg = int(st.get("cur_nimg", round(ck.get("kimg", 0.0) * 1000)))
            self.batch_idx = int(st.get("batch_idx", 0))
            self.cur_tick = int(st.get("cur_tick", 0))
            self.train_seconds = float(st.get("train_seconds", 0.0))
            pl = st.get("pl_mean")
            pl = torch.as_tensor(0.0 if pl is None else pl, dtype=torch.float32)
            self.pl_mean = pl.to(self.device).reshape([])
            if int(st.get("batch", self.config.batch)) != self.config.batch or \
                    int(st.get("world_size", self.dist.world_size)) != self.dist.world_size:
                log.warning("%s: resumed with another batch or process count: the data stream "
                            "and random draws differ from an uninterrupted run", source)
        else:
            self.cur_nimg = int(round(float(ck.get("kimg", 0.0)) * 1000))
            log.warning("%s: no training_state; continuing from kimg %.1f with fresh counters",
                        source, self.cur_nimg / 1000)
        if self.config.channels_last:
            for m in (self.G, self.D, self.G_ema):
                m.to(memory_format=torch.channels_last)

    # -- step -----------------------------------------------------------------------------

    def _autocast(self):
        if self.config.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device, torch.float32, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.config.channels_last else x

    def _draw(self, phase: int, n: int) -> dict:
        g = losses.torch_rng(self.device, self.config.seed, self.dist.rank, self.batch_idx, phase)
        cfg = self.G.config
        z = torch.randn(n, cfg.z_dim, generator=g, device=self.device)
        z2 = torch.randn(n, cfg.z_dim, generator=g, device=self.device)
        cutoff = losses.mixing_cutoffs(n, cfg.num_ws, self.config.style_mixing_prob, g, self.device)
        noise = self.G.make_noise(n, "random", generator=g, device=self.device)
        return {"z": z, "z2": z2, "cutoff": cutoff, "noise": noise, "generator": g}

    def run_G(self, draw: dict, G: Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mapping (with style mixing) and synthesis of a draw.

        Returns:
            ``(maps [N, 9, R, R], w_plus [N, num_ws, w_dim], w [N, w_dim] of the first latents)``.
        """
        G = self.G if G is None else G
        num_ws = G.config.num_ws
        w = G.mapping(draw["z"])  # [N, w_dim]
        w_plus = w[:, None, :].repeat(1, num_ws, 1)
        if self.config.style_mixing_prob > 0:  # no .any() test: it would sync a GPU every call
            w2 = G.mapping(draw["z2"])[:, None, :].expand(-1, num_ws, -1)
            w_plus = losses.style_mix(w_plus, w2, draw["cutoff"])
        maps = G.synthesis(w_plus, draw["noise"], fused_modconv=self.config.fused_modconv)
        if self.config.channels_last:
            maps = maps.contiguous(memory_format=torch.channels_last)
        return maps, w_plus, w

    def _sync_grads(self, module: nn.Module) -> None:
        params = [p for p in module.parameters() if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        if self.dist.distributed and params:
            flat = torch.cat([p.grad.flatten() for p in params])
            dist.all_reduce(flat)
            flat /= self.dist.world_size
            off = 0
            for p in params:
                n = p.numel()
                p.grad.copy_(flat[off:off + n].view_as(p.grad))
                off += n
        for p in params:
            torch.nan_to_num(p.grad, nan=0.0, posinf=1e5, neginf=-1e5, out=p.grad)

    def _g_main(self) -> dict:
        self.G.requires_grad_(True)
        self.D.requires_grad_(False)
        draw = self._draw(_PHASE_G_MAIN, self.batch_per_rank)
        with self._autocast():
            maps, _, w = self.run_G(draw)
            logits = self.D(maps)
        loss = losses.g_loss_nonsat(logits)
        self.G_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.G)
        self.G_opt.step()
        w_mean = all_reduce_mean(w.detach().float().mean(dim=0, keepdim=True), self.dist)
        self.G.update_w_avg(w_mean)
        return {"loss/G": loss.detach(), "scores/fake": logits.detach().float().mean()}

    def _g_reg(self) -> dict:
        self.G.requires_grad_(True)
        self.D.requires_grad_(False)
        draw = self._draw(_PHASE_G_REG, self.pl_batch)
        maps, w_plus, _ = self.run_G(draw)
        h, w = maps.shape[-2:]
        pl_noise = torch.randn(maps.shape, generator=draw["generator"], device=self.device) / math.sqrt(h * w)
        lengths = losses.path_lengths(maps, w_plus, pl_noise)
        batch_mean = all_reduce_mean(lengths.detach().mean().clone(), self.dist)
        penalty, self.pl_mean = losses.path_length_penalty(lengths, self.pl_mean, self.config.pl_decay,
                                                      batch_mean)
        loss = penalty.mean() * (self.config.pl_weight * self.config.pl_interval)
        self.G_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.G)
        self.G_opt.step()
        return {"loss/pl_penalty": penalty.detach().mean(), "pl_mean": self.pl_mean.clone()}

    def _d_main(self, real: torch.Tensor) -> dict:
        self.G.requires_grad_(False)
        self.D.requires_grad_(True)
        draw = self._draw(_PHASE_D_MAIN, self.batch_per_rank)
        with self._autocast():
            with torch.no_grad():
                fake, _, _ = self.run_G(draw)
            fake_logits = self.D(fake.detach())
            real_logits = self.D(real)
        loss = losses.d_loss_logistic(real_logits, fake_logits)
        self.D_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.D)
        self.D_opt.step()
        return {"loss/D": loss.detach(), "scores/real": real_logits.detach().float().mean()}

    def _d_reg(self, real: torch.Tensor) -> dict:
        self.G.requires_grad_(False)
        self.D.requires_grad_(True)
        r1 = losses.r1_penalty(self.D, real)
        loss = r1.mean() * (self.config.r1_gamma / 2 * self.config.r1_interval)
        self.D_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync_grads(self.D)
        self.D_opt.step()
        return {"loss/r1_penalty": r1.detach().mean()}

    def step(self, real: torch.Tensor) -> dict:
        """One training iteration on this rank's real batch.

        Phases: G main; G path-length (every ``pl_interval`` steps); D main; D R1 (every
        ``r1_interval`` steps); EMA update; counters.

        Args:
            real: ``[batch_per_rank, 9, R, R]`` real maps in [-1, 1].

        Returns:
            Statistics of this step as 0-d detached tensors (this rank's values; no device sync).
        """
        cfg = self.config
        real = self._prep(real)
        stats = self._g_main()
        if cfg.pl_weight > 0 and self.batch_idx % cfg.pl_interval == 0:
            stats.update(self._g_reg())
        stats.update(self._d_main(real))
        if cfg.r1_gamma > 0 and self.batch_idx % cfg.r1_interval == 0:
            stats.update(self._d_reg(real))
        self.G.requires_grad_(False)
        self.D.requires_grad_(False)
        beta = losses.ema_beta(cfg.batch, cfg.ema_kimg, self.cur_nimg, cfg.ema_rampup)
        losses.ema_update(self.G_ema, self.G, beta)
        self.cur_nimg += cfg.batch
        self.batch_idx += 1
        return stats

    PHASES = ("G_main", "G_pl", "D_main", "D_r1")

    def run_phase(self, name: str, real: torch.Tensor | None = None) -> dict:
        """Run one phase of :meth:`step` alone (benchmarks, tests): G_main, G_pl, D_main, D_r1.

        The optimizer steps, but the EMA and the counters do not move.

        Args:
            name: one of :attr:`PHASES`.
            real: ``[batch_per_rank, 9, R, R]`` real maps (the D phases).

        Returns:
            The phase's statistics.
        """
        if name == "G_main":
            out = self._g_main()
        elif name == "G_pl":
            out = self._g_reg()
        elif name in ("D_main", "D_r1"):
            if real is None:
                raise MganError(f"phase {name} needs a real batch")
            real = self._prep(real)
            out = self._d_main(real) if name == "D_main" else self._d_reg(real)
        else:
            raise MganError(f"unknown phase {name!r}; expected one of {', '.join(self.PHASES)}")
        self.G.requires_grad_(False)
        self.D.requires_grad_(False)
        return out

    # -- samples and files ----------------------------------------------------------------

    def sample_latents(self) -> dict:
        """Fixed latents of the sample grids (:func:`sample_latents`)."""
        return sample_latents(self.G.config, self.config.seed, self.config.num_samples)

    def samples(self, latents: dict | None = None) -> torch.Tensor:
        """G_ema maps of the fixed sample latents, ``[S, 9, R, R]`` on the CPU."""
        lat = self.sample_latents() if latents is None else latents
        return sample_maps(self.G_ema, lat, self.device)

    def train(
        self,
        dataset,
        run_dir: str | os.PathLike | None,
        *,
        training_options: Mapping | None = None,
        workers: int = 0,
        progress_fn: Callable[[int, int, dict | None], None] | None = None,
        abort_fn: Callable[[], bool] | None = None,
        final_latents: bool = True,
    ) -> TrainResult:
        """Train until ``config.kimg`` thousand images (or ``abort_fn()``), writing the run folder.

        Args:
            dataset: real materials, ``dataset[i] -> [9, R, R]`` (:func:`open_dataset`).
            run_dir: output folder (rank 0 writes; None: no files at all).
            training_options: stored in each checkpoint (and ``training_options.json`` by the CLI).
            workers: data-loading worker processes per rank (0: in the main process).
            progress_fn: called after every step as ``(cur_nimg, total_nimg, None)`` and at every
                tick as ``(cur_nimg, total_nimg, stats_dict)``.
            abort_fn: polled every step; True stops after the step with a final snapshot
                (``latest.pt``) so that ``--resume`` continues.
            final_latents: at the end (not on abort), compute and store the initial latents.

        Returns:
            :class:`TrainResult`.
        """
        cfg = self.config
        res = getattr(dataset, "resolution", None)
        if res != self.G.config.resolution:
            raise DataError(f"the dataset gives {res}² maps but the generator makes "
                            f"{self.G.config.resolution}²")
        total_nimg = int(round(cfg.kimg * 1000))
        main = self.dist.is_main
        out = Path(run_dir) if (run_dir is not None and main) else None
        opts = dict(training_options or {})
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            truncate_stats(out / "stats.jsonl", self.cur_nimg)
        sample_lat = self.sample_latents()
        last_ckpt = None
        session_start = time.perf_counter()
        t_prev = session_start
        seconds_before = self.train_seconds
        data = batch_iterator(dataset, cfg.batch, self.dist, self.batch_idx, workers,
                              pin_memory=self.device.type == "cuda")
        if out is not None and self.cur_nimg == 0:
            reals = torch.from_numpy(np.stack([dataset[i] for i in range(cfg.num_samples)]))
            write_sheet(out / "reals.png", reals)
            write_sheet(out / f"samples-{0:06d}.png", self.samples(sample_lat))
        tick_start_nimg = self.cur_nimg
        acc: dict[str, list[torch.Tensor]] = {}
        aborted = False
        stop_local = False
        log.info("training from kimg %.3f to %.3f, batch %d (%d per process x %d), %s on %s",
                 self.cur_nimg / 1000, total_nimg / 1000, cfg.batch, self.batch_per_rank,
                 self.dist.world_size, cfg.precision, self.device)
        while self.cur_nimg < total_nimg:
            real = next(data)
            for k, v in self.step(real).items():
                acc.setdefault(k, []).append(v)
            stop_local = stop_local or (bool(abort_fn()) if abort_fn is not None else False)
            at_tick = self.cur_nimg >= min(tick_start_nimg + cfg.tick_kimg * 1000, total_nimg)
            stop = stop_local
            if self.dist.distributed:
                # All ranks must stop at the same step: agree every 16 steps and at ticks (an
                # all-reduce per step would stall a GPU pipeline).
                stop = False
                if at_tick or self.batch_idx % 16 == 0:
                    flag = torch.tensor([1.0 if stop_local else 0.0], device=self.device)
                    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                    stop = bool(flag.item() > 0)
            aborted = stop and self.cur_nimg < total_nimg
            done = self.cur_nimg >= total_nimg or aborted
            if progress_fn is not None:
                progress_fn(self.cur_nimg, total_nimg, None)
            if not done and not at_tick:
                continue
            # -- tick --
            now = time.perf_counter()
            tick_time = now - t_prev
            self.train_seconds = seconds_before + (now - session_start)
            stats = self._tick_stats(acc, tick_time, self.cur_nimg - tick_start_nimg)
            acc = {}
            t_prev = now
            prev_nimg, tick_start_nimg = tick_start_nimg, self.cur_nimg
            if out is not None:
                append_jsonl(out / "stats.jsonl", stats)
            log.info(status_line(stats))
            if progress_fn is not None:
                progress_fn(self.cur_nimg, total_nimg, stats)
            self.cur_tick += 1
            snap = _crossed(prev_nimg, self.cur_nimg, cfg.snapshot_kimg) or done
            if _crossed(prev_nimg, self.cur_nimg, cfg.sample_kimg) or done:
                if out is not None:
                    write_sheet(out / f"samples-{kimg_tag(self.cur_nimg)}.png", self.samples(sample_lat))
            if snap:
                check_consistency({"G": self.G, "D": self.D, "G_ema": self.G_ema}, self.dist, self.device)
                latents = None
                if done and not aborted and final_latents and out is not None:
                    latents = compute_initial_latents(self.G_ema, steps=cfg.latent_steps, device=self.device)
                if out is not None:
                    last_ckpt = self._write_snapshot(out, opts, latents)
            t_prev = time.perf_counter() if snap else t_prev  # exclude file time from the next tick
            if done:
                break
        return TrainResult(run_dir=str(out) if out is not None else None, cur_nimg=self.cur_nimg,
                           kimg=self.cur_nimg / 1000, steps=self.batch_idx, aborted=aborted,
                           checkpoint=None if last_ckpt is None else str(last_ckpt),
                           seconds=time.perf_counter() - session_start)

    def _tick_stats(self, acc: dict, tick_time: float, tick_nimg: int) -> dict:
        keys = sorted(acc)
        rows = [torch.stack([torch.stack([torch.as_tensor(x, device=self.device).double().reshape([])
                                          for x in acc[k]]).sum(),
                             torch.tensor(float(len(acc[k])), dtype=torch.float64, device=self.device)])
                for k in keys]
        vals = torch.stack(rows) if rows else torch.zeros(1, 2, dtype=torch.float64, device=self.device)
        if self.dist.distributed:
            dist.all_reduce(vals)
        vals = vals.cpu()
        stats: dict[str, Any] = {
            "tick": self.cur_tick,
            "kimg": round(self.cur_nimg / 1000, 4),
            "cur_nimg": self.cur_nimg,
            "steps": self.batch_idx,
            "time": round(self.train_seconds, 2),
            "sec_per_tick": round(tick_time, 3),
            "sec_per_kimg": round(tick_time / max(tick_nimg, 1) * 1000, 3),
            "imgs_per_s": round(tick_nimg / max(tick_time, 1e-9), 3),
        }
        for i, k in enumerate(keys):
            s, n = vals[i].tolist()
            stats[k] = s / n if n else None
        stats["lr_g"] = self.G_opt.param_groups[0]["lr"]
        stats["lr_d"] = self.D_opt.param_groups[0]["lr"]
        stats["ema_beta"] = losses.ema_beta(self.config.batch, self.config.ema_kimg, self.cur_nimg,
                                     self.config.ema_rampup)
        stats["mem_cpu_peak_gb"] = round(peak_rss_gb(), 3)
        if self.device.type == "cuda":
            stats["mem_gpu_peak_gb"] = round(torch.cuda.max_memory_allocated(self.device) / 2**30, 3)
            torch.cuda.reset_peak_memory_stats(self.device)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in stats.items()}

    def _write_snapshot(self, out: Path, opts: Mapping, latents: Mapping | None) -> Path:
        ck = self.checkpoint(opts, latents)
        path = out / f"network-snapshot-{kimg_tag(self.cur_nimg)}.pt"
        ckpt_io.write_checkpoint(path, ck)
        latest = out / "latest.pt"
        tmp = out / f".latest.pt.{os.getpid()}.tmp"
        try:  # a hard link costs nothing; the rename keeps latest.pt whole at every moment
            if tmp.exists():
                tmp.unlink()
            os.link(path, tmp)
            os.replace(tmp, latest)
        except OSError:
            if tmp.exists():
                tmp.unlink()
            ckpt_io.write_checkpoint(latest, ck)
        return path


def _crossed(prev_nimg: int, cur_nimg: int, every_kimg: float) -> bool:
    every = every_kimg * 1000.0
    return math.floor(cur_nimg / every) > math.floor(prev_nimg / every)
