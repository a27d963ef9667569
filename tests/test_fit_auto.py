"""``--precision auto`` and ``--threads auto``: decided from the CPU and a measurement, logged."""

import os

import pytest

torch = pytest.importorskip("torch")

from mgan_runtime import sysinfo  # noqa: E402
from mgan_training import device, fit_cli  # noqa: E402
from mgan_training import fit as fitting  # noqa: E402
from mgan_training.networks import toy_generator  # noqa: E402

CPU = torch.device("cpu")


def test_cpu_info_names_model_and_isa():
    info = sysinfo.cpu_info()
    assert info["cores"] >= 1 and isinstance(info["model"], str) and info["model"]
    assert set(info["isa"]) <= set(sysinfo.ISA_FLAGS)
    if os.path.exists("/proc/cpuinfo"):
        assert set(info["isa"]) <= sysinfo.cpu_flags()


def test_requested_precisions_pass_and_bad_ones_fail(monkeypatch, caplog):
    assert fitting.choose_precision("fp32", CPU) == ("fp32", "requested")
    assert fitting.choose_precision("bf16", CPU)[0] == "bf16"
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx2", "fma"})
    precision, why = fitting.choose_precision("bf16", CPU)     # honoured, with a warning: emulated
    assert precision == "bf16" and "no native bf16" in why
    with caplog.at_level("WARNING"):
        assert fitting.resolve_precision("bf16", CPU) == "bf16"
    assert "emulated" in caplog.text
    with pytest.raises(fitting.MganError, match="precision"):
        fitting.choose_precision("fp16", CPU)


def test_auto_is_fp32_without_native_bf16(monkeypatch):
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx2", "fma"})
    called = []
    precision, why = fitting.choose_precision("auto", CPU, 256, lambda p: called.append(p) or 1.0)
    assert precision == "fp32" and "no native bf16" in why
    assert called == []                      # no measurement where bf16 is emulated


def test_auto_is_fp32_where_onednn_is_capped_below_bf16(monkeypatch):
    """ONEDNN_MAX_CPU_ISA=AVX2 on a CPU with AMX: oneDNN then has no bf16 arithmetic (bf16
    convolutions 8x and a fit iteration 23x slower than fp32 on an AMX Xeon), whatever
    /proc/cpuinfo says."""
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx2", "amx_bf16", "avx512_bf16"})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx2")
    called = []
    precision, why = fitting.choose_precision("auto", CPU, 256, lambda p: called.append(p) or 1.0)
    assert precision == "fp32" and "capped at AVX2" in why and called == []
    assert sysinfo.cpu_info()["isa_caps"]["ONEDNN_MAX_CPU_ISA"] == "avx2"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")     # a cap that keeps AMX
    assert fitting.choose_precision("auto", CPU, 256, {"fp32": 1.0, "bf16": 0.4}.get)[0] == "bf16"
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "AVX512_CORE")           # the older name
    assert sysinfo.onednn_isa_cap() == "AVX512_CORE"
    assert sysinfo.native_bf16_flags({"amx_bf16"}) == []
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "ALL")
    assert sysinfo.onednn_isa_cap() is None
    assert sysinfo.native_bf16_flags({"amx_bf16", "avx2"}) == ["amx_bf16"]


def test_bf16_features_run_where_onednn_has_no_bf16():
    """On an AVX2-only CPU (here: oneDNN capped at AVX2) oneDNN's fused bf16 convolution
    raises; ``--precision bf16`` must still run the VGG feature loss (PyTorch's own bf16
    path) with the same values as fp32 up to bf16 rounding, and auto must take fp32."""
    import subprocess
    import sys
    code = """
import torch
from mgan_training import vgg as V
from mgan_training import fit as fitting
from mgan_training.fit.loss import feature_distances
assert not V.onednn_bf16_available()
print(fitting.choose_precision("auto", torch.device("cpu"), 256)[0])
state = {k: v for k, v in V.random_vgg_state("caffe", seed=1).items()
         if k.split(".")[0] in V.USED_CONVS}
g = torch.Generator().manual_seed(0)
x0 = torch.rand(2, 3, 32, 32, generator=g)
t0 = torch.rand(2, 3, 32, 32, generator=g)
out = []
for dt in (torch.float32, torch.bfloat16):
    net = V.VGGFeatures(state, "torchvision").to(dt).to(memory_format=torch.channels_last)
    x = x0.to(dt).contiguous(memory_format=torch.channels_last).requires_grad_(True)
    with torch.no_grad():
        targets = net(t0.to(dt).contiguous(memory_format=torch.channels_last))
    assert V.conv_relu_fusable(net.conv1_1, x) == (dt == torch.float32)
    loss = sum(d.sum() for d in feature_distances(net, x, targets))
    loss.backward()
    out.append((float(loss), x.grad.double()))
(l32, g32), (l16, g16) = out
assert abs(l16 - l32) <= 0.05 * l32, (l16, l32)
assert float((g16 - g32).norm() / g32.norm()) < 0.1
print("ok")
"""
    env = dict(os.environ, ONEDNN_MAX_CPU_ISA="AVX2", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["fp32", "ok"]


def test_auto_measures_and_never_picks_the_slower_path(monkeypatch):
    monkeypatch.setattr(device, "cpu_flags", lambda: {"avx2", "amx_bf16"})
    slow_bf16 = {"fp32": 1.0, "bf16": 0.95}.get
    precision, why = fitting.choose_precision("auto", CPU, 256, slow_bf16)
    assert precision == "fp32" and "not faster" in why and "bf16 0.95 s" in why
    precision, why = fitting.choose_precision("auto", CPU, 256, {"fp32": 1.0, "bf16": 0.4}.get)
    assert precision == "bf16" and "amx_bf16" in why and "fp32 1 s" in why
    assert fitting.choose_precision("auto", CPU, 64, slow_bf16)[0] == "fp32"   # small images


def test_precision_probe_times_both_precisions():
    G = toy_generator(seed=0)
    probe = fitting.precision_probe(G, None, CPU, views=1, repeats=1)
    for p in ("fp32", "bf16"):
        t = probe(p)
        assert 0 < t < 30


def test_threads_auto_ignores_the_load_average(monkeypatch):
    """A job that ended a moment ago still weighs on the 1-minute load average; auto must
    decide from what runs now."""
    monkeypatch.setattr(os, "getloadavg", lambda: (64.0, 64.0, 64.0))
    monkeypatch.setattr(sysinfo, "busy_cores", lambda sample_seconds=0.3: 0.1)
    assert fit_cli.auto_threads() == (os.cpu_count() or 1)
    monkeypatch.setattr(sysinfo, "busy_cores", lambda sample_seconds=0.3: float(os.cpu_count()))
    assert fit_cli.auto_threads() == 1


def test_busy_cores_measures_a_busy_process():
    if sysinfo.busy_cores(0.05) is None:
        pytest.skip("no /proc/stat on this system")
    import multiprocessing
    import time

    def spin(seconds):
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass

    p = multiprocessing.get_context("fork").Process(target=spin, args=(1.5,))
    p.start()
    try:
        time.sleep(0.2)
        busy = sysinfo.busy_cores(0.5)
    finally:
        p.join()
    assert busy is not None and busy >= 0.7


def test_free_cores_respects_affinity_and_ranks(monkeypatch):
    monkeypatch.setattr(sysinfo, "busy_cores", lambda sample_seconds=0.3: 0.0)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert sysinfo.usable_cores() <= 2                  # a 2-CPU slot of a 64-core host
    assert sysinfo.free_cores() <= 2
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    n = sysinfo.usable_cores()
    assert sysinfo.free_cores(processes=4) == max(1, n // 4)   # ranks share the free cores


_REUSE_PROBE = r"""
import resource, sys
import numpy as np
from mgan_runtime.sysinfo import retain_freed_memory
print(retain_freed_memory(), file=sys.stderr)
faults = []
for _ in range(3):                       # 96 MB, above glibc's largest mmap threshold (32 MB)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = np.ones(96 << 20, np.uint8)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    del a
print(" ".join(map(str, faults)))
"""


def _reuse_faults(allocator: str) -> tuple[list[int], str]:
    import subprocess
    import sys
    env = dict(os.environ, MGAN_MALLOC=allocator)
    done = subprocess.run([sys.executable, "-c", _REUSE_PROBE], env=env, capture_output=True,
                          text=True, check=True)
    return [int(x) for x in done.stdout.split()], done.stderr.strip()


def test_retained_memory_is_reused_without_page_faults():
    """mgan-fit's allocator setting: a freed 96 MB block comes back without faulting its pages
    in again; glibc's default unmaps it and faults every page in at every allocation. (How many
    faults a page costs depends on the kernel: large folios fault 4 KB to 2 MB at a time.)"""
    retained, why = _reuse_faults("retain")
    if "keeps freed memory" not in why:
        pytest.skip(f"the allocator is left as it is here: {why}")
    system, why_system = _reuse_faults("system")
    assert "keeps freed memory" in why and "MGAN_MALLOC=system" in why_system
    assert min(system) >= 20                          # the default: new pages every time
    assert retained[0] >= min(system) // 2            # retained: new pages the first time,
    assert max(retained[1:]) <= min(system) // 10     # then the same ones again


def test_opting_out_leaves_the_allocator(monkeypatch):
    monkeypatch.setenv("MGAN_MALLOC", "system")
    assert sysinfo.retain_freed_memory() == "system allocator (MGAN_MALLOC=system)"
