"""torch.distributed for training: process info, gradient all-reduce, identical networks on every rank."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from mgan_runtime.errors import MganError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in a (possibly single-process) run."""

    rank: int = 0                          # global rank
    world_size: int = 1                    # number of processes
    local_rank: int = 0                    # rank on this node (CUDA device index)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str | None = None) -> tuple[DistInfo, torch.device]:
    """Join the ``torchrun`` process group when launched by it (``WORLD_SIZE`` > 1).

    Backend: NCCL on CUDA, gloo on the CPU. Without torchrun's environment nothing is
    initialized and a single-process :class:`DistInfo` is returned.

    Args:
        device: "cpu", "cuda" or None (CUDA when available).

    Returns:
        ``(DistInfo, torch.device)``; on CUDA the device is ``cuda:LOCAL_RANK``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise MganError("device cuda: no CUDA device is available")
    dev = torch.device("cuda", local % max(torch.cuda.device_count(), 1)) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1:
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo",
                                    device_id=dev if use_cuda else None)
        log.info("rank %d/%d (local %d) on %s, backend %s", rank, world, local, dev,
                 dist.get_backend())
    return DistInfo(rank=rank, world_size=world, local_rank=local), dev


def all_reduce_mean(t: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """``t`` summed over the ranks and divided by their number, in place (as is, alone)."""
    if info.distributed:
        dist.all_reduce(t)
        t /= info.world_size
    return t


def broadcast_module(module: nn.Module, info: DistInfo) -> None:
    """Copy rank 0's parameters and buffers of ``module`` to every rank (in place)."""
    if not info.distributed:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def module_fingerprint(module: nn.Module) -> torch.Tensor:
    """float64 ``[2]``: sum and sum of squares of all parameters and buffers (a sync check)."""
    with torch.no_grad():
        ts = [t.detach().double() for t in list(module.parameters()) + list(module.buffers())]
        s = sum(t.sum() for t in ts)
        q = sum(t.square().sum() for t in ts)
    return torch.stack([torch.as_tensor(s), torch.as_tensor(q)]).cpu()


def check_consistency(modules: Mapping[str, nn.Module], info: DistInfo, device) -> None:
    """Raise ``RuntimeError`` if any module differs from rank 0's (bitwise fingerprint)."""
    if not info.distributed:
        return
    for name, m in modules.items():
        fp = module_fingerprint(m).to(device)
        ref = fp.clone()
        dist.broadcast(ref, src=0)
        if not torch.equal(fp, ref):
            raise RuntimeError(f"rank {info.rank}: {name} diverged from rank 0 "
                               f"({fp.tolist()} vs {ref.tolist()})")
