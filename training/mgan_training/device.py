"""Devices and number formats: the device a run uses, bf16 or fp32, and model copies in them."""

from __future__ import annotations

import copy
import logging

import torch
from torch import nn

from mgan_runtime.errors import MganError
from mgan_runtime.sysinfo import (
    NATIVE_BF16_FLAGS,
    cpu_flags,
    cpu_has_native_bf16,
    cpu_info,
    native_bf16_flags,
    onednn_isa_cap,
)

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16")


def flush_denormals() -> bool:
    """Have this process's CPU kernels treat subnormal floats as zero (FTZ and DAZ).

    Optimizing a trained generator's latent toward constant maps drives its noise and
    gradients into the subnormal range, where x86 arithmetic takes a slow path: the 200
    embedding steps of a training snapshot's initial latents took 20 minutes on one AVX2 core
    without this and a minute with it (docs/benchmarks.md). Values below 1.2e-38 become 0,
    far below anything these networks resolve. A process-wide switch, so the commands that
    train or compute initial latents (``mgan-train``, ``finish_cli``) call it once at the
    start.

    Returns:
        whether the CPU supports it.
    """
    return bool(torch.set_flush_denormal(True))


def resolve_device(device: str = "auto") -> torch.device:
    """``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise MganError(f"device must be auto, cpu or cuda[:N], found {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise MganError("device cuda: no CUDA device is available (use the CPU)")
    if dev.type not in ("cpu", "cuda"):
        raise MganError(f"device must be auto, cpu or cuda[:N], found {device!r}")
    return dev


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU has bf16 matrix units (AMX-BF16 or AVX512-BF16; Linux /proc/cpuinfo)."""
    return cpu_has_native_bf16()


BF16_MIN_RESOLUTION = 128   # below, bf16 was measured slower on the CPU (conversion overhead)
BF16_MIN_SPEEDUP = 1.15     # "auto" takes bf16 only if the probe finds it at least this much faster


def choose_precision(precision: str, device: torch.device, resolution: int = 256,
                     probe=None) -> tuple[str, str]:
    """``(precision, reason)``: "auto" becomes bf16 only where it is native and, given a
    :func:`precision_probe`, measured at least :data:`BF16_MIN_SPEEDUP` times faster in this
    process; fp32 everywhere else (emulated bf16 is many times slower)."""
    if precision != "auto":
        if precision not in PRECISIONS:
            raise MganError(f"precision must be auto, fp32 or bf16, found {precision!r}")
        if precision == "bf16" and device.type == "cpu" and not native_bf16_flags(cpu_flags()):
            return precision, ("requested, but this CPU has no native bf16 (or oneDNN may not use "
                               "it): emulated, 20x or more slower than fp32 (--precision auto "
                               "takes fp32 here)")
        return precision, "requested"
    if resolution < BF16_MIN_RESOLUTION:
        return "fp32", (f"working resolution {resolution} < {BF16_MIN_RESOLUTION}: bf16 "
                        f"conversions cost more than they save")
    if device.type == "cuda":
        if not torch.cuda.is_bf16_supported():
            return "fp32", "this CUDA device has no bf16"
        native = f"{torch.cuda.get_device_name(device)} has bf16"
    else:
        hardware = cpu_flags()
        flags = native_bf16_flags(hardware)
        if not flags:
            if hardware & set(NATIVE_BF16_FLAGS):     # the CPU has them: the cap took them away
                return "fp32", (f"oneDNN is capped at {onednn_isa_cap()} by the environment, "
                                f"which has no bf16 arithmetic: bf16 would be emulated, many "
                                f"times slower")
            return "fp32", "this CPU has no native bf16 (no amx_bf16 or avx512_bf16): bf16 " \
                           "would be emulated, many times slower"
        native = f"the CPU has {' and '.join(flags)}"
    if probe is None:
        return "bf16", f"{native} (not measured)"
    t32, t16 = probe("fp32"), probe("bf16")
    measured = f"generator + features, forward and backward: fp32 {t32:.3g} s, bf16 {t16:.3g} s"
    if t16 * BF16_MIN_SPEEDUP <= t32:
        return "bf16", f"{native}; measured {measured}"
    return "fp32", f"{native}, but bf16 is not faster here; measured {measured}"


def resolve_precision(precision: str, device: torch.device, resolution: int = 256,
                      probe=None) -> str:
    """``"auto"`` -> "bf16" or "fp32" by :func:`choose_precision` (the reason is logged);
    "fp32" and "bf16" pass."""
    chosen, reason = choose_precision(precision, device, resolution, probe)
    log_precision(precision, chosen, reason)
    return chosen


def log_precision(requested: str, chosen: str, reason: str) -> None:
    """Log :func:`choose_precision`'s decision: "auto" at info level, a requested precision
    only when it is a bad choice here (a warning)."""
    if requested == "auto":
        log.info("precision auto -> %s: %s", chosen, reason)
    elif reason != "requested":
        log.warning("--precision %s: %s", chosen, reason)


def onednn_bf16_available() -> bool:
    """Whether oneDNN runs bf16 convolutions on this CPU at all (AVX-512 BW/VL/DQ or
    AVX-NE-CONVERT, as oneDNN finds it under ``ONEDNN_MAX_CPU_ISA``). An AVX2-only CPU has
    neither: oneDNN's fused bf16 call raises there, and bf16 goes through PyTorch's slow path."""
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check is not None and check())


def cpu_kernels() -> dict:
    """What PyTorch's CPU kernels use here, for reports and benchmarks: :func:`cpu_info` with
    ``"aten_isa"`` (the vector instruction set ATen's own kernels were dispatched to, e.g.
    AVX512 or AVX2; ``ATEN_CPU_CAPABILITY`` can lower it) and ``"onednn_bf16"`` (whether oneDNN
    runs bf16 convolutions at all)."""
    return {**cpu_info(), "aten_isa": torch.backends.cpu.get_cpu_capability(),
            "onednn_bf16": onednn_bf16_available()}


def precision_dtype(precision: str) -> torch.dtype:
    return torch.bfloat16 if precision == "bf16" else torch.float32


def model_copy(module: nn.Module | None, precision: str, channels_last: bool = False):
    """The module itself (fp32) or a frozen bf16 copy; channels_last converts a copy too."""
    if module is None or (precision == "fp32" and not channels_last):
        return module
    out = copy.deepcopy(module).to(precision_dtype(precision))
    if channels_last:
        out = out.to(memory_format=torch.channels_last)
    return out.requires_grad_(False)
