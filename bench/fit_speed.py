"""Seconds per iteration of the latent fit at the paper's configuration; prints JSON.

    python bench/fit_speed.py [--iters 3] [--warmup 1] [--configs fp32,bf16,...] [--device cpu]

Paper configuration: the full-size generator (256², 14 W+ rows, 13 noise maps; random weights,
since only the speed matters), 7 views at 256², the VGG-19 feature loss (random weights in the
torchvision layout: the real file is not on this machine; the network and its cost are the
same), strategy 3, persistent Adam, one start. Each configuration runs ``--warmup`` untimed and
``--iters`` timed iterations of :func:`mgan_training.fit.fit_latent` (timestamps from its
callback); the median is reported. "x2" configurations time the two-start warm-up (a batch of
two latents). The load average is recorded: the machine is shared, so numbers move with it.

Configurations (all with the unfused modulation unless "fused"): ``fp32`` (NCHW), ``fp32-cl``
(channels_last copies of generator and VGG), ``bf16`` (generator and VGG on bf16 copies of their
weights; W+, noise, render, pixel loss and Adam stay fp32), ``bf16-cl`` (the default of
``mgan-fit --precision auto`` on this CPU), ``bf16-cl-fused``, ``bf16-cl-x2`` (the two-start
warm-up as a batch of two latents, the CUDA default) and ``bf16-cl-x2-rows`` (the two starts row
by row in each iteration, the CPU default).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

from mgan_runtime.capture import Capture, grid_views
from mgan_training.fit import FitConfig, Views, fit_latent, mean_latent
from mgan_training.networks import Generator, GeneratorConfig
from mgan_training.render import render_flash
from mgan_training.vgg import VGGFeatures, load_vgg_state, random_vgg_state

CONFIGS = {
    "fp32": dict(precision="fp32", channels_last=False),
    "fp32-cl": dict(precision="fp32", channels_last=True),
    "bf16": dict(precision="bf16", channels_last=False),
    "bf16-cl": dict(precision="bf16", channels_last=True),
    "bf16-cl-fused": dict(precision="bf16", channels_last=True, fused_modconv=True),
    "bf16-cl-x2": dict(precision="bf16", channels_last=True, starts=2, batch_starts=True),
    "bf16-cl-x2-rows": dict(precision="bf16", channels_last=True, starts=2, batch_starts=False),
}


def _vgg(seed: int = 0) -> VGGFeatures:
    state = random_vgg_state("torchvision", seed)
    # through the real loader's renaming (torchvision keys -> conv names), without a file
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "vgg19-dcbb9e9d.pth")
        torch.save(state, path)
        used, layout = load_vgg_state(path)
    return VGGFeatures(used, layout, source="random weights, torchvision layout")


def _capture(G, device, views: int) -> Views:
    pos = grid_views()[:views]
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        w = G.mapping(torch.randn(1, G.config.z_dim, generator=g).to(device))
        maps = G.synthesis(G.truncate(w), G.make_noise(1, "random", device=device))
        imgs = render_flash(maps.float(), pos, pos, [1500.0] * 3, 6.848).cpu().numpy()
    cap = Capture(imgs, pos, pos, [1500.0] * 3, 6.848)
    return Views.from_capture(cap, device)


def time_config(G, views, vgg, name, spec, iters, warmup) -> dict:
    spec = dict(spec)
    starts = spec.pop("starts", 1)
    cfg = FitConfig(iterations=warmup + iters, init="mean", select_iterations=warmup + iters,
                    **spec)
    code = mean_latent(G)
    start_set = {"mean": code} if starts == 1 else {"a": code, "b": code}
    stamps = []
    t0 = time.perf_counter()
    fit_latent(G, views, cfg, vgg, start_set,
               callback=lambda it, info: stamps.append(time.perf_counter()))
    setup = stamps[0] - t0 if stamps else float("nan")
    times = np.diff([t0] + stamps)[warmup:]
    return {"config": name, **{k: v for k, v in spec.items()}, "starts": starts,
            "seconds_per_iteration": float(statistics.median(times)),
            "all": [round(float(t), 3) for t in times], "first_iteration_s": round(setup, 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iters", type=int, default=3, help="timed iterations per configuration")
    p.add_argument("--warmup", type=int, default=1, help="untimed iterations per configuration")
    p.add_argument("--configs", default="fp32,fp32-cl,bf16,bf16-cl",
                   help=f"comma-separated, from {','.join(CONFIGS)}")
    p.add_argument("--views", type=int, default=7)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(resolution=args.resolution)).to(device).eval().requires_grad_(False)
    with torch.no_grad():
        for layer in G.synthesis.layers:
            layer.noise_strength.fill_(0.1)
    vgg = _vgg().to(device)
    views = _capture(G, device, args.views)
    load0 = os.getloadavg()
    results = []
    for name in args.configs.split(","):
        if name not in CONFIGS:
            print(f"unknown config {name!r}", file=sys.stderr)
            return 2
        results.append(time_config(G, views, vgg, name, CONFIGS[name], args.iters, args.warmup))
        print(json.dumps(results[-1]), file=sys.stderr, flush=True)
    out = {
        "benchmark": "fit_speed",
        "setup": {"generator": "full size (256², 14 W+ rows, 13 noise maps), random weights",
                  "views": args.views, "resolution": args.resolution,
                  "vgg": "VGG-19 to relu4_2 with RANDOM weights in the torchvision layout (the "
                         "real vgg19-dcbb9e9d.pth is not on this machine; the cost is the same)",
                  "strategy": 3, "optimizer": "adam", "iters": args.iters, "warmup": args.warmup},
        "machine": {"device": str(device), "cpu": platform.processor() or platform.machine(),
                    "threads": torch.get_num_threads(), "torch": torch.__version__,
                    "cuda": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                    "loadavg_before": [round(x, 2) for x in load0],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
        "results": results,
        "target": {"cpu_seconds_per_iteration": 3.0, "h100_seconds_for_2000_iterations": 20.0},
        "reference": "authors' code: 14-28 s per iteration on this 2-core CPU (reference 9.3)",
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
