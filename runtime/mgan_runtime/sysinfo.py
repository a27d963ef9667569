"""What this machine is and how busy it is now: CPU model, instruction-set features, busy cores.

Used to choose threads and precision at run time (``mgan-fit --threads auto --precision
auto``) and printed by every benchmark, so that a figure is never read as if it came from
another CPU. Linux reads ``/proc``; elsewhere the functions fall back to what ``os`` and
``platform`` know. No torch here (the runtime never imports it).
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
import time

# the features that decide kernels and precision on x86 (matrix units, vector width, fma)
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx_vnni", "avx512f", "avx512bw",
             "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16",
             "amx_int8", "neon", "asimd", "sve")
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
# oneDNN (PyTorch's CPU convolutions) uses no instruction set above ONEDNN_MAX_CPU_ISA (older
# name DNNL_MAX_CPU_ISA) where it is set; these caps leave it no bf16 arithmetic, so bf16 is then
# emulated even on a CPU with NATIVE_BF16_FLAGS (a fit iteration 23x slower than fp32 under AVX2
# on an AMX Xeon)
ONEDNN_ISA_ENV = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")
# the variables that cap the kernels' instruction set: oneDNN's, MKL's (matrix products) and
# ATen's own vector kernels (all three set to AVX2 make an AVX-512 CPU run an AVX2 CPU's code)
ISA_CAP_ENV = ONEDNN_ISA_ENV + ("MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY")
ONEDNN_CAPS_WITHOUT_BF16 = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE",
                            "AVX512_CORE_VNNI")
# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX = -1, -2, -4
ALLOCATOR_ENV = "MGAN_MALLOC"          # "system" leaves the C allocator as it is


def _cpuinfo() -> dict:
    info = {}
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model", "flags", "Features") \
                        and key not in info:
                    info[key] = value.strip()
                if "model name" in info and ("flags" in info or "Features" in info):
                    break
    except OSError:
        pass
    return info


def _flags(info: dict) -> set[str]:
    return set((info.get("flags") or info.get("Features") or "").split())


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``), empty where they cannot be read."""
    return _flags(_cpuinfo())


def native_bf16_flags(flags: set[str] | None = None) -> list[str]:
    """Which of :data:`NATIVE_BF16_FLAGS` the CPU has (``flags``: default :func:`cpu_flags`),
    sorted; none where :func:`onednn_isa_cap` keeps oneDNN from using them."""
    if onednn_isa_cap() in ONEDNN_CAPS_WITHOUT_BF16:
        return []
    return sorted((cpu_flags() if flags is None else flags) & set(NATIVE_BF16_FLAGS))


def cpu_has_native_bf16() -> bool:
    """Whether the CPU computes bf16 in hardware (AMX-BF16 or AVX512-BF16) and oneDNN may use
    it (:func:`native_bf16_flags`). Without, bf16 convolutions are emulated, many times slower
    than fp32."""
    return bool(native_bf16_flags())


def usable_cores() -> int:
    """Cores this process may use: its CPU affinity, and a cgroup CPU quota (containers) where
    one is set; at least 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    try:
        with open("/sys/fs/cgroup/cpu.max", encoding="ascii") as f:
            quota, period = f.read().split()[:2]
        if quota != "max" and int(period) > 0:
            n = min(n, max(1, int(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


def onednn_isa_cap() -> str | None:
    """The instruction-set cap that oneDNN obeys (``ONEDNN_MAX_CPU_ISA``, else
    ``DNNL_MAX_CPU_ISA``; upper case), None where neither is set or it is ``ALL``/``DEFAULT``."""
    for name in ONEDNN_ISA_ENV:
        value = os.environ.get(name, "").strip().upper()
        if value:
            return None if value in ("ALL", "DEFAULT") else value
    return None


def cpu_info() -> dict:
    """``{"model", "machine", "cores", "usable_cores", "isa"}``: the CPU model name,
    architecture (with ``"family_model"``, e.g. ``"25/17"``, on x86: the model name alone may not
    tell two CPU generations apart), logical cores, the cores this process may use (:func:`usable_cores`) and
    which of :data:`ISA_FLAGS` it has (for benchmark output and reports); with ``"isa_caps"``
    added where the environment caps the libraries' kernels below the CPU's own instruction set
    (:data:`ISA_CAP_ENV` that are set, with their values), which then decides their speed."""
    info = _cpuinfo()                               # /proc/cpuinfo read once
    model = info.get("model name") or platform.processor() or platform.machine()
    flags = _flags(info)
    out = {"model": model, "machine": platform.machine(), "cores": os.cpu_count() or 1,
           "usable_cores": usable_cores(), "isa": [f for f in ISA_FLAGS if f in flags]}
    if info.get("cpu family") and info.get("model"):
        out["family_model"] = f"{info['cpu family']}/{info['model']}"
    caps = {k: os.environ[k] for k in ISA_CAP_ENV if os.environ.get(k, "").strip()}
    if caps:
        out["isa_caps"] = caps
    return out


def _cpu_times() -> tuple[int, int] | None:
    """``(busy, total)`` jiffies over all CPUs since boot, from ``/proc/stat``."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    v = [int(x) for x in fields[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)            # idle + iowait
    total = sum(v[:8])                                   # guest time is counted in user
    return total - idle, total


def busy_cores(sample_seconds: float = 0.3) -> float | None:
    """How many cores other processes keep busy now, measured over ``sample_seconds`` (this
    process sleeps meanwhile). Unlike the load average, a job that has just ended no longer
    counts. ``None`` where ``/proc/stat`` cannot be read."""
    a = _cpu_times()
    if a is None:
        return None
    time.sleep(sample_seconds)
    b = _cpu_times()
    if b is None or b[1] <= a[1]:
        return None
    return (b[0] - a[0]) / (b[1] - a[1]) * (os.cpu_count() or 1)


def free_cores(sample_seconds: float = 0.3, processes: int = 1) -> int:
    """Cores not busy now (:func:`busy_cores`, rounded) among the :func:`usable_cores`, shared
    by ``processes`` that decide at the same moment (ranks of one job); at least 1. All usable
    cores where the usage cannot be measured."""
    usable = usable_cores()
    busy = busy_cores(sample_seconds)
    free = usable if busy is None else \
        min(usable, (os.cpu_count() or 1) - int(busy + 0.5))
    return max(1, free // max(1, processes))


def retain_freed_memory() -> str:
    """Have the C allocator (glibc's malloc) keep freed memory for the next allocation instead
    of giving it back to the kernel, and say what was done (for logs and reports).

    A fit allocates the same large tensors at every iteration (VGG features of all views:
    60-150 MB each at 256²). glibc serves every block above 32 MB (its largest mmap threshold)
    with a fresh ``mmap`` and unmaps it on free, so the kernel faults in and zeroes every page
    again at every iteration: at the paper's size, 180 000 page faults per bf16 iteration and
    810 000 per fp32 one (2.4 s of kernel time; ``bench/allocator.py``: 1.24x and 1.41x faster
    retained). Served from the heap, which is never trimmed, the same memory is reused. The
    price is a resident size that stays at its peak (1.1-1.3x). Process-wide, so called by the
    command-line entry points only, never on import; ``MGAN_MALLOC=system`` opts out. A no-op
    off glibc (macOS, Windows, musl)."""
    if os.environ.get(ALLOCATOR_ENV, "").strip().lower() == "system":
        return f"system allocator ({ALLOCATOR_ENV}=system)"
    if not sys.platform.startswith("linux"):
        return "system allocator (not Linux)"
    try:
        libc = ctypes.CDLL("libc.so.6")
        version = libc.gnu_get_libc_version
        version.restype = ctypes.c_char_p
        glibc = version().decode()
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return "system allocator (not glibc)"
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    ok = (mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1) == 1
          and mallopt(_M_TOP_PAD, 64 << 20) == 1)
    if not ok:
        return f"system allocator (glibc {glibc} refused mallopt)"
    return f"glibc {glibc} malloc keeps freed memory (no mmap, no trim)"
