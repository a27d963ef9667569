"""The fit's fast paths against the general ones, alternating in one process; prints JSON.

    python bench/fit_paths.py [--precisions fp32,bf16] [--views 9] [--threads N] [--rounds 8]
                              [--model paper|CHECKPOINT]

A fit evaluates a frozen copy of the generator for one start at a time and the VGG-19 feature
loss against fixed targets, and takes faster paths for both than the general code:

* ``generator``: the paper-size generator's forward and backward to W+ and the noise maps.
  ``fast``: the fit's copy (``fit.engine.generator_copy``: weight terms precomputed, so
  ``ModulatedConv._frozen_single``: style and demodulation as one per-channel pass each, gain
  folded, activation in place, bf16 up-sampling through the stride-2 convolution's input
  gradient); ``precomputed``: that copy with ``one_sample_path`` off (the weight terms
  precomputed, the unfused form per layer: the fit before the one-sample path); ``general``:
  the same weights in the same dtype and memory format without precomputation
  (``device.model_copy``: the unfused form that training and export use);
  ``all_channels_last``: the fit's copy with every layer channels_last (before the layers of at
  most ``networks.NCHW_MAX_CHANNELS`` channels ran NCHW; the same as ``fast`` for the paper's
  generator, whose layers all have more). ``--model models/default/model.pt`` times the
  default model instead of the paper-size one.
* ``features``: VGG-19 to relu4_2 on ``--views`` views at 256², forward and input gradient of
  the four feature terms. ``fast``: ``fit.loss.feature_distances`` (each term inside its layer,
  its gradient added in one pass); ``general``: the features, then ``squared_distance``.

Each round times one call of each (after an untimed one), in turn, so that both see the same
machine load; the figures are the median and the minimum of ``--rounds`` rounds and the ratio
of the medians to the fast path's (above 1: the fast path is faster). Random weights: only the
speed matters. The CPU model and ISA are printed with the results.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fit_speed import bench_vgg  # noqa: E402

from mgan_runtime.sysinfo import retain_freed_memory  # noqa: E402
from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint  # noqa: E402
from mgan_training.device import cpu_kernels, model_copy, precision_dtype  # noqa: E402
from mgan_training.fit import mean_latent  # noqa: E402
from mgan_training.fit.engine import generator_copy  # noqa: E402
from mgan_training.fit.loss import feature_distances, squared_distance  # noqa: E402
from mgan_training.networks import Generator, GeneratorConfig, precompute_weights  # noqa: E402


def _alternate(fns: dict, rounds: int) -> dict:
    times = {k: [] for k in fns}
    for f in fns.values():
        f()
    for _ in range(rounds):
        for k, f in fns.items():
            f()                                      # untimed: the same state for both
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    out = {k: {"median_s": round(statistics.median(v), 4), "min_s": round(min(v), 4)}
           for k, v in times.items()}
    for k in times:
        if k != "fast":
            out[f"ratio_{k}_to_fast"] = round(statistics.median(times[k])
                                              / statistics.median(times["fast"]), 3)
    return out


def generator_paths(G, precision: str, rounds: int) -> dict:
    dt = precision_dtype(precision)
    code = mean_latent(G)
    w = code.w_plus.to(dt).requires_grad_(True)
    noise = [n.to(dt).requires_grad_(True) for n in code.noise]
    pre = generator_copy(G, precision, True)
    for m in pre.modules():
        if hasattr(m, "one_sample_path"):
            m.one_sample_path = False
    copies = {"fast": generator_copy(G, precision, True), "precomputed": pre,
              "general": model_copy(G, precision, True),
              "all_channels_last": precompute_weights(model_copy(G, precision, True), 0)}

    def run(M):
        def f():
            w.grad = None
            for n in noise:
                n.grad = None
            M.synthesis(w, noise, fused_modconv=False).float().square().mean().backward()
        return f
    return _alternate({k: run(M) for k, M in copies.items()}, rounds)


def feature_paths(vgg, precision: str, views: int, rounds: int) -> dict:
    dt = precision_dtype(precision)
    Vx = model_copy(vgg, precision, True)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(views, 3, 256, 256, generator=g).to(dt).contiguous(
        memory_format=torch.channels_last).requires_grad_(True)
    with torch.no_grad():
        targets = [t.detach() for t in Vx(torch.rand_like(x))]

    def fast():
        x.grad = None
        sum(feature_distances(Vx, x, targets)).sum().backward()

    def general():
        x.grad = None
        sum(squared_distance(f, t) for f, t in zip(Vx(x), targets)).sum().backward()
    return _alternate({"fast": fast, "general": general}, rounds)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--views", type=int, default=9)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--model", default="paper",
                   help="paper (the paper's generator, random weights) or a checkpoint path "
                        "(models/default/model.pt: the default model)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    allocator = retain_freed_memory()
    torch.manual_seed(0)
    if args.model == "paper":
        G = Generator(GeneratorConfig()).requires_grad_(False)
    else:
        G = generator_from_checkpoint(load_checkpoint(args.model)).eval().requires_grad_(False)
    vgg = bench_vgg()
    results = []
    for prec in [s for s in args.precisions.split(",") if s]:
        results.append({"precision": prec,
                        "generator": generator_paths(G, prec, args.rounds),
                        "features": feature_paths(vgg, prec, args.views, args.rounds)})
        print(json.dumps(results[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"benchmark": "fit_paths",
                      "machine": {"cpu": cpu_kernels(), "threads": torch.get_num_threads(),
                                  "allocator": allocator, "torch": torch.__version__},
                      "setup": {"views": args.views, "rounds": args.rounds,
                                "model": args.model},
                      "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
