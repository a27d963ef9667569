"""Seconds per iteration of the latent fit at the paper's size, against the compute floor and the
authors' loop in the same run; prints JSON.

    python bench/fit_speed.py [--iters 3] [--warmup 1] [--configs authors,fp32-cl,bf16-cl,default]
                              [--views 9] [--threads N] [--device cpu|cuda]
    python bench/fit_speed.py --device cuda --gpu-fit 2000      # the H100 figure (one script)

Setup: the full-size generator (256², 14 W+ rows, 13 noise maps; random weights, since only the
speed matters), ``--views`` views at 256² (9, as a real capture), the VGG-19 feature loss
(random weights in the torchvision layout: the real file is not on this machine; the network
and its cost are the same), strategy 3.

What it prints:

* ``machine``: CPU model and the ISA features found (AVX2, AVX-512, AMX...), threads, load, and
  the C allocator setting (``--allocator retain``, what ``mgan-fit`` does: freed memory is
  reused, no page faults per iteration; ``system``: glibc's defaults; ``bench/allocator.py``
  compares the two in child processes). The retained heap grows for the first 3-4 iterations:
  ``--warmup 3`` or more for steady figures.
* ``floor``: the multiply-accumulates of one iteration, counted by
  ``torch.utils.flop_counter`` (VGG-19 to relu4_2 forward per view, its input gradient, the
  generator forward and backward), divided by the fp32 rate measured here (the best of a
  2048² matmul and a 256-channel 3x3 convolution, at the same threads): the time an fp32
  iteration cannot go below. The bf16 rate and floor are printed too where bf16 is native.
* ``results``: each configuration's median seconds per iteration and its ratio to the floor
  (with the page faults, kernel seconds per iteration and peak resident size of its timed
  iterations):
  - ``authors``: the authors' loop as reference sections 3-4 describe it, same machine, same
    threads: fp32 NCHW, the whole VGG-19 feature stack (37 layers, average pooling, features
    hooked at relu1_1, relu1_2, relu3_2, relu4_2), a new Adam built at every iteration, the
    target features computed once;
  - ``fp32``, ``fp32-cl``, ``bf16``, ``bf16-cl``: our loop, one start, at that precision and
    memory format; ``bf16-cl-x2-rows`` / ``fp32-cl-x2-rows``: the two-start warm-up (the starts
    one after the other in each iteration, the CPU default); ``bf16-cl-x2``: as one batch;
    ``fp32-cl-fvK``, ``bf16-cl-fvK`` (K = 1, 2, 3): the opt-in cheaper schedule
    ``--feature-views K`` (the feature loss of K views per iteration, in turn; the pixel loss
    of all);
  - ``default``: what ``mgan-fit`` does with no flags: ``--threads auto``, ``--precision
    auto`` (its probe included), the two starts for ``select_iterations`` iterations, then one.
    Its ``seconds_per_iteration_2000`` is the average over a 2000-iteration fit from the
    measured warm-up and steady iterations, and ``warmup_overhead`` what the second start adds.
* ``ratios``: the authors' loop over each configuration (x faster).
* ``breakdown`` (``--breakdown``): each part of an iteration timed alone against its MAC floor
  (generator, render, VGG; each VGG convolution forward and backward to its input, in GMAC/s),
  at fp32 and, where bf16 is native, bf16: where the gap to the floor is.

Timings move with the machine's load (recorded): the ratios in one run are what to quote.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch
from torch import nn

from mgan_runtime.capture import Capture, grid_views
from mgan_runtime.sysinfo import cpu_has_native_bf16, free_cores, retain_freed_memory
from mgan_training.device import cpu_kernels
from mgan_training.fit import (
    FitConfig,
    Views,
    choose_precision,
    fit_latent,
    mean_latent,
    precision_probe,
)
from mgan_training.networks import Generator, GeneratorConfig
from mgan_training.render import clamp_maps, render_flash
from mgan_training.vgg import VGG19_CONVS, VGGFeatures, load_vgg_state, random_vgg_state

CONFIGS = {
    "fp32": dict(precision="fp32", channels_last=False),
    "fp32-cl": dict(precision="fp32", channels_last=True),
    "bf16": dict(precision="bf16", channels_last=False),
    "bf16-cl": dict(precision="bf16", channels_last=True),
    "bf16-cl-fused": dict(precision="bf16", channels_last=True, fused_modconv=True),
    "bf16-cl-x2": dict(precision="bf16", channels_last=True, starts=2, batch_starts=True),
    "bf16-cl-x2-rows": dict(precision="bf16", channels_last=True, starts=2, batch_starts=False),
    "fp32-cl-x2-rows": dict(precision="fp32", channels_last=True, starts=2, batch_starts=False),
}
# the opt-in cheaper schedule (mgan-fit --feature-views K): VGG on K views per iteration
CONFIGS.update({f"{p}-cl-fv{k}": dict(precision=p, channels_last=True, feature_views=k)
                for p in ("fp32", "bf16") for k in (1, 2, 3)})
SPECIAL = ("authors", "default")


def bench_vgg(seed: int = 0) -> VGGFeatures:
    state = random_vgg_state("torchvision", seed)
    # through the real loader's renaming (torchvision keys -> conv names), without a file
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "vgg19-dcbb9e9d.pth")
        torch.save(state, path)
        used, layout = load_vgg_state(path)
    return VGGFeatures(used, layout, source="random weights, torchvision layout")


def _capture(G, device, views: int) -> Views:
    pos = np.concatenate([grid_views(), grid_views(distance=20.0)])[:views]
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        w = G.mapping(torch.randn(1, G.config.z_dim, generator=g).to(device))
        maps = G.synthesis(G.truncate(w), G.make_noise(1, "random", device=device))
        imgs = render_flash(maps.float(), pos, pos, [1500.0] * 3, 6.848).cpu().numpy()
    cap = Capture(imgs, pos, pos, [1500.0] * 3, 6.848)
    return Views.from_capture(cap, device)


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ---- the compute floor -----------------------------------------------------------------------

def _macs(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 2.0


@contextlib.contextmanager
def _unfused(vgg):
    """VGG's ReLUs as separate calls while MACs are counted: the flop counter does not see
    oneDNN's fused convolution (``vgg.conv_relu``), which is the same arithmetic."""
    fuse = getattr(vgg, "fuse_relu", None)
    if fuse is not None:
        vgg.fuse_relu = False
    try:
        yield
    finally:
        if fuse is not None:
            vgg.fuse_relu = fuse


def count_macs(G, vgg, views: Views) -> dict:
    """Multiply-accumulates of one fp32 iteration (one start), by part."""
    with _unfused(vgg):
        return _count_macs(G, vgg, views)


def _count_macs(G, vgg, views: Views) -> dict:
    device = views.images.device
    code = mean_latent(G)
    x = views.images.clone().requires_grad_(True)
    vgg_fwd = _macs(lambda: vgg(views.images))

    def vgg_both():
        sum(f.square().mean() for f in vgg(x)).backward()

    vgg_total = _macs(vgg_both)
    w = code.w_plus.to(device).requires_grad_(True)
    noise = [n.to(device) for n in code.noise]

    def gen_both():
        G.synthesis(w, noise, fused_modconv=False).square().mean().backward()

    gen_fwd = _macs(lambda: G.synthesis(w.detach(), noise, fused_modconv=False))
    gen_total = _macs(gen_both)
    v = len(views)
    return {"vgg_forward_per_view_gmac": vgg_fwd / v / 1e9,
            "vgg_forward_and_input_grad_gmac": vgg_total / 1e9,
            "generator_forward_gmac": gen_fwd / 1e9,
            "generator_forward_and_backward_gmac": gen_total / 1e9,
            "iteration_gmac": (vgg_total + gen_total) / 1e9}


def _timed(fn, repeats: int, reduce=statistics.median) -> float:
    """``reduce`` (median, or min) of the seconds of ``repeats`` calls of ``fn`` after one
    untimed call."""
    fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(reduce(t))


def _best_time(fn, repeats: int = 3) -> float:
    return _timed(fn, repeats, min)


def measure_rate(device, dtype=torch.float32) -> dict:
    """GMAC/s of a 2048² matmul and of a 256-channel 3x3 convolution (9 x 64²), channels_last."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2048, 2048, generator=g).to(device, dtype)
    b = torch.randn(2048, 2048, generator=g).to(device, dtype)

    def mm():
        a @ b
        _sync(device)

    x = torch.randn(9, 256, 64, 64, generator=g).to(device, dtype).contiguous(
        memory_format=torch.channels_last)
    conv = nn.Conv2d(256, 256, 3, padding=1, bias=False).to(device, dtype).to(
        memory_format=torch.channels_last).requires_grad_(False)

    def cv():
        conv(x)
        _sync(device)

    mm_rate = 2048 ** 3 / _best_time(mm) / 1e9
    conv_rate = 9 * 64 * 64 * 256 * 256 * 9 / _best_time(cv) / 1e9
    return {"matmul_2048_gmac_s": round(mm_rate, 1), "conv3x3_256_gmac_s": round(conv_rate, 1),
            "gmac_s": round(max(mm_rate, conv_rate), 1)}


# ---- the authors' loop (reference sections 3.2 and 4) --------------------------------------

class FullVGG19(nn.Module):
    """torchvision's ``vgg19().features`` stack (all 37 layers, average pooling as the newer
    code), random weights, with the four features taken after ReLUs 1, 3, 13 and 22."""

    TAPS = (1, 3, 13, 22)

    def __init__(self, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        layers = []
        for name, c_in, c_out in VGG19_CONVS:
            conv = nn.Conv2d(c_in, c_out, 3, padding=1)
            with torch.no_grad():
                conv.weight.normal_(0, (2.0 / (c_in * 9)) ** 0.5, generator=g)
                conv.bias.zero_()
            layers += [conv, nn.ReLU()]
            if name.endswith(("1_2", "2_2", "3_4", "4_4", "5_4")):
                layers.append(nn.AvgPool2d(2))
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.255]).reshape(1, 3, 1, 1))
        self.requires_grad_(False)

    def forward(self, x):
        x = (x - self.mean) / self.std
        out = []
        for i, layer in enumerate(self.features):     # the whole stack runs, as theirs
            x = layer(x)
            if i in self.TAPS:
                out.append(x)
        return out


def authors_loop(G, views: Views, iters: int, warmup: int) -> dict:
    """The reference's loop: fp32 NCHW, full VGG stack, new Adam every iteration, 10 W+ / 10 noise,
    loss 1 pix + 0.1 feat over the concatenated weighted features, targets computed once."""
    device = views.images.device
    vgg = FullVGG19().to(device)
    with torch.no_grad():
        targets = vgg(views.images)
    code = mean_latent(G)
    w = code.w_plus.to(device).clone().requires_grad_(True)
    noise = [n.to(device).clone().requires_grad_(True) for n in code.noise]
    weights = {"L": np.array([1, 1, 4, 8]) / 14, "N": np.array([8, 8, 2, 1]) / 19}
    times = []
    u0 = resource.getrusage(resource.RUSAGE_SELF)
    for it in range(warmup + iters):
        if it == warmup:
            u0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        phase = "L" if it % 20 < 10 else "N"
        opt = torch.optim.Adam([w] if phase == "L" else noise, lr=0.02, betas=(0.9, 0.999))
        maps = clamp_maps(G.synthesis(w, noise, fused_modconv=True))
        r = render_flash(maps, None, None, views.light_power, views.image_size,
                         geometry=views.geometry(1))
        pix = (r - views.images).square().mean()
        fr = torch.cat([(k * f).flatten() for k, f in zip(weights[phase], vgg(r))])
        ft = torch.cat([(k * f).flatten() for k, f in zip(weights[phase], targets)])
        loss = pix + 0.1 * (fr - ft).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    t = times[warmup:]
    return {"config": "authors", "precision": "fp32", "channels_last": False,
            "seconds_per_iteration": float(statistics.median(t)),
            "all": [round(x, 3) for x in t], **_usage(u0, iters)}


# ---- our loop ------------------------------------------------------------------------------

def time_config(G, views, vgg, name, spec, iters, warmup) -> dict:
    spec = dict(spec)
    starts = spec.pop("starts", 1)
    cfg = FitConfig(iterations=warmup + iters, init="mean", select_iterations=warmup + iters,
                    **spec)
    code = mean_latent(G)
    start_set = {"mean": code} if starts == 1 else {"a": code, "b": code}
    stamps, usage = [], []
    t0, u0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)

    def mark(it, info):
        stamps.append(time.perf_counter())
        usage.append(resource.getrusage(resource.RUSAGE_SELF))

    fit_latent(G, views, cfg, vgg, start_set, callback=mark)
    setup = stamps[0] - t0 if stamps else float("nan")
    times = np.diff([t0] + stamps)[warmup:]
    return {"config": name, **{k: v for k, v in spec.items()}, "starts": starts,
            "seconds_per_iteration": float(statistics.median(times)),
            "all": [round(float(t), 3) for t in times], "first_iteration_s": round(setup, 2),
            **_usage(([u0] + usage)[warmup], iters, usage[-1])}     # the timed iterations only


def _usage(start, iters: int, end=None) -> dict:
    """Minor page faults and kernel CPU seconds per iteration since ``start`` (getrusage), and
    the process's peak resident size: where the C allocator's share of an iteration shows."""
    end = end or resource.getrusage(resource.RUSAGE_SELF)
    return {"page_faults_per_iteration": round((end.ru_minflt - start.ru_minflt) / max(1, iters)),
            "system_seconds_per_iteration": round((end.ru_stime - start.ru_stime) / max(1, iters), 3),
            "peak_rss_mb": round(end.ru_maxrss / 1024)}


def default_command(G, views, vgg, iters, warmup, device, total: int = 2000) -> dict:
    """``mgan-fit`` with no flags: threads auto, precision auto (probe timed), two starts for
    ``select_iterations`` iterations, then one; averaged over a ``total``-iteration fit."""
    threads_before = torch.get_num_threads()
    t0 = time.perf_counter()
    threads = free_cores() if device.type == "cpu" else threads_before
    torch.set_num_threads(threads)
    probe = precision_probe(G, vgg, device, channels_last=True)
    precision, why = choose_precision("auto", device, G.config.resolution, probe)
    decide_s = time.perf_counter() - t0
    n_sel = FitConfig().select_iterations
    two = time_config(G, views, vgg, "default-warmup", dict(precision=precision, channels_last=True,
                      starts=2, batch_starts=device.type == "cuda"), iters, warmup)
    one = time_config(G, views, vgg, "default-steady", dict(precision=precision,
                      channels_last=True), iters, warmup)
    t2, t1 = two["seconds_per_iteration"], one["seconds_per_iteration"]
    avg = (decide_s + n_sel * t2 + (total - n_sel) * t1) / total
    torch.set_num_threads(threads_before)
    return {"config": "default", "threads": threads, "precision": precision,
            "precision_reason": why, "decision_seconds": round(decide_s, 2),
            "warmup_seconds_per_iteration": t2, "steady_seconds_per_iteration": t1,
            "warmup_all": two["all"], "steady_all": one["all"],
            "seconds_per_iteration": t1,
            "select_iterations": n_sel, f"seconds_per_iteration_{total}": avg,
            "warmup_overhead": (n_sel * (t2 - t1) + decide_s) / (total * t1)}


def gpu_fit(G, views, vgg, iterations: int) -> dict:
    """One whole default fit on the device (the H100 target: 2000 iterations in <= 20 s)."""
    device = views.images.device
    precision, why = choose_precision("auto", device, G.config.resolution)
    cfg = FitConfig(iterations=iterations, precision=precision)
    from mgan_training.fit import initial_latents
    starts = initial_latents(G, None, names=("mean", "low_roughness"))
    _sync(device)
    t0 = time.perf_counter()
    res = fit_latent(G, views, cfg, vgg, starts)
    _sync(device)
    return {"iterations": iterations, "precision": precision, "precision_reason": why,
            "seconds": time.perf_counter() - t0, "status": res.status}


def breakdown(G, vgg, views: Views, precision: str, rate_gmac_s: float, repeats: int = 3) -> dict:
    """Where one iteration's time goes, part by part, each against its own MAC floor.

    Parts (one start, channels_last, ``precision``): the generator forward and backward to
    W+ and noise; clamp and render of every view, forward and backward; the feature network's
    forward and input gradient on every view; each VGG convolution alone (forward, and backward
    to its input: the two passes a fit runs), with its GMAC/s against ``rate_gmac_s``; and the
    element-wise rest of the feature network (ReLU, pooling, normalization: the VGG time minus
    its convolutions).
    """
    from mgan_training.device import model_copy, precision_dtype
    from mgan_training.fit.engine import generator_copy
    from mgan_training.fit.loss import feature_distances, render_views
    from mgan_training.render import clamp_maps
    dt = precision_dtype(precision)
    dev = views.images.device
    Gx = generator_copy(G, precision, True)      # as the fit: weight terms computed once
    Vx = model_copy(vgg, precision, True)
    code = mean_latent(G)
    w = code.w_plus.to(dev, dt).requires_grad_(True)
    noise = [n.to(dev, dt).requires_grad_(True) for n in code.noise]
    out = {"precision": precision, "threads": torch.get_num_threads()}

    def gen():
        m = Gx.synthesis(w, noise, fused_modconv=False)
        m.float().square().mean().backward()
    gen_gmac = _macs(gen) / 1e9
    out["generator"] = {"seconds": _timed(gen, repeats), "gmac": gen_gmac}

    maps = torch.zeros(1, 9, *views.images.shape[-2:], device=dev).uniform_(-0.5, 0.5)
    maps.requires_grad_(True)

    def ren():
        r = render_views(clamp_maps(maps), views, None)
        r.square().mean().backward()
    out["render"] = {"seconds": _timed(ren, repeats)}

    x = views.images.to(dt).contiguous(memory_format=torch.channels_last).requires_grad_(True)
    with torch.no_grad():
        targets = [t.detach() for t in Vx(x)]

    def feats():
        x.grad = None
        sum(feature_distances(Vx, x, targets)).sum().backward()   # as the fit computes them
    with _unfused(Vx):
        vgg_gmac = _macs(feats) / 1e9
    out["vgg"] = {"seconds": _timed(feats, repeats), "gmac": vgg_gmac}

    layers, conv_s = [], 0.0
    if isinstance(vgg, VGGFeatures):
        n, r = len(views), views.images.shape[-1]
        sizes = {"1": r, "2": r // 2, "3": r // 4, "4": r // 8}
        for name, c_in, c_out in VGG19_CONVS:
            conv = getattr(Vx, name, None)
            if conv is None:
                continue
            hw = sizes[name[4]]
            xi = torch.randn(n, c_in, hw, hw, device=dev, dtype=dt).contiguous(
                memory_format=torch.channels_last).requires_grad_(True)
            y = conv(xi)
            gy = torch.randn_like(y)
            macs = n * hw * hw * c_in * c_out * 9 / 1e9
            with torch.no_grad():
                f_s = _timed(lambda c=conv, a=xi: c(a), repeats)
            b_s = _timed(lambda o=y, a=xi, g=gy: torch.autograd.grad(o, a, g, retain_graph=True),
                         repeats)
            conv_s += f_s + b_s
            layers.append({"layer": name, "gmac": round(macs, 2), "forward_s": round(f_s, 4),
                           "backward_input_s": round(b_s, 4),
                           "forward_gmac_s": round(macs / f_s, 1),
                           "backward_gmac_s": round(macs / max(b_s, 1e-9), 1)})
        out["vgg"]["convolutions_seconds"] = conv_s
        out["vgg"]["elementwise_seconds"] = out["vgg"]["seconds"] - conv_s
        out["vgg_layers"] = layers
    for k in ("generator", "vgg"):
        out[k]["floor_seconds"] = out[k]["gmac"] / rate_gmac_s
        out[k]["ratio_to_floor"] = out[k]["seconds"] / out[k]["floor_seconds"]
    out["rate_gmac_s"] = rate_gmac_s
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iters", type=int, default=3, help="timed iterations per configuration")
    p.add_argument("--warmup", type=int, default=1, help="untimed iterations per configuration")
    p.add_argument("--configs", default="authors,fp32-cl,bf16-cl,bf16-cl-x2-rows,default",
                   help=f"comma-separated, from {','.join(SPECIAL + tuple(CONFIGS))}")
    p.add_argument("--views", type=int, default=9)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--no-floor", action="store_true", help="skip the MAC count and rate")
    p.add_argument("--breakdown", action="store_true",
                   help="also time the parts of one iteration (generator, render, VGG, each VGG "
                        "convolution) against their MAC floors, at fp32 and, where native, bf16")
    p.add_argument("--allocator", choices=("retain", "system"), default="retain",
                   help="retain (what mgan-fit does): glibc keeps freed memory for reuse; system: "
                        "glibc's defaults (bench/allocator.py compares the two)")
    p.add_argument("--gpu-fit", type=int, default=0, metavar="N",
                   help="also time one whole default fit of N iterations (for --device cuda)")
    args = p.parse_args(argv)
    names = [c for c in args.configs.split(",") if c]
    bad = [c for c in names if c not in CONFIGS and c not in SPECIAL]
    if bad:
        print(f"fit_speed: unknown config(s) {', '.join(bad)}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    allocator = retain_freed_memory() if args.allocator == "retain" else "system allocator"
    device = torch.device(args.device)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(resolution=args.resolution)).to(device).eval().requires_grad_(False)
    with torch.no_grad():
        for layer in G.synthesis.layers:
            layer.noise_strength.fill_(0.1)
    vgg = bench_vgg().to(device)
    views = _capture(G, device, args.views)
    load0 = os.getloadavg()
    cpu = cpu_kernels()
    print(json.dumps({"cpu": cpu, "threads": torch.get_num_threads(), "allocator": allocator}),
          file=sys.stderr, flush=True)

    floor = {}
    if not args.no_floor:
        floor = count_macs(G, vgg, views)
        rate = measure_rate(device)
        floor["fp32_rate"] = rate
        floor["fp32_floor_seconds"] = floor["iteration_gmac"] / rate["gmac_s"]
        if device.type == "cuda" or cpu_has_native_bf16():
            r16 = measure_rate(device, torch.bfloat16)
            floor["bf16_rate"] = r16
            floor["bf16_floor_seconds"] = floor["iteration_gmac"] / r16["gmac_s"]
        print(json.dumps({"floor": floor}), file=sys.stderr, flush=True)

    results = []
    for name in names:
        if floor and name == names[-1]:      # the rate again, late: keep the better reading
            again = measure_rate(device)
            if again["gmac_s"] > floor["fp32_rate"]["gmac_s"]:
                floor["fp32_rate"] = again
                floor["fp32_floor_seconds"] = floor["iteration_gmac"] / again["gmac_s"]
                for r in results:
                    r["ratio_to_fp32_floor"] = r["seconds_per_iteration"] / \
                        floor["fp32_floor_seconds"]
        if name == "authors":
            r = authors_loop(G, views, args.iters, args.warmup)
        elif name == "default":
            r = default_command(G, views, vgg, args.iters, args.warmup, device)
        else:
            r = time_config(G, views, vgg, name, CONFIGS[name], args.iters, args.warmup)
        if floor:
            r["ratio_to_fp32_floor"] = r["seconds_per_iteration"] / floor["fp32_floor_seconds"]
        results.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    by = {r["config"]: r for r in results}
    ratios = {}
    if "authors" in by:
        a = by["authors"]["seconds_per_iteration"]
        ratios = {f"authors/{k}": a / r["seconds_per_iteration"] for k, r in by.items()
                  if k != "authors"}
        if "default" in by:
            ratios["authors/default_2000"] = a / by["default"]["seconds_per_iteration_2000"]
    out = {
        "benchmark": "fit_speed",
        "setup": {"generator": "full size (256², 14 W+ rows, 13 noise maps), random weights",
                  "views": args.views, "resolution": args.resolution,
                  "vgg": "VGG-19 to relu4_2 with RANDOM weights in the torchvision layout (the "
                         "real vgg19-dcbb9e9d.pth is not on this machine; the cost is the same)",
                  "strategy": 3, "iters": args.iters, "warmup": args.warmup},
        "machine": {"device": str(device), "cpu": cpu, "threads": torch.get_num_threads(),
                    "torch": torch.__version__, "allocator": allocator,
                    "cuda": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                    "loadavg_before": [round(x, 2) for x in load0],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
        "floor": floor,
        "results": results,
        "ratios": ratios,
    }
    if args.breakdown:
        fp32_rate = (floor.get("fp32_rate") or measure_rate(device))["gmac_s"]
        out["breakdown"] = [breakdown(G, vgg, views, "fp32", fp32_rate, max(args.iters, 1))]
        if device.type == "cuda" or cpu_has_native_bf16():
            bf16_rate = (floor.get("bf16_rate") or measure_rate(device, torch.bfloat16))["gmac_s"]
            out["breakdown"].append(breakdown(G, vgg, views, "bf16", bf16_rate, max(args.iters, 1)))
        for b in out["breakdown"]:
            print(json.dumps({"breakdown": b}), file=sys.stderr, flush=True)
    if args.gpu_fit:
        out["gpu_fit"] = gpu_fit(G, views, vgg, args.gpu_fit)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
