"""Training speed of mgan-train: images/s of G and D steps, regularization included. Prints JSON.

    python bench/train.py [--configs small,paper] [--iters 2] [--paper-iters 1] [--threads N]

For each config the variants fp32 / bf16 autocast x channels_last off / on are built side by
side and timed interleaved (round-robin, so that load on a shared machine hits them alike).
Each of the four phases of a training step (G main, G path length, D main, D R1) is timed on
its own; a step costs ``G_main + D_main + G_pl / pl_interval + D_r1 / r1_interval``, the
regularization amortized exactly as in training, and ``imgs_per_s = batch / step``. Data
loading is not included (it runs in loader workers); its cost per image is reported apart.
The paper config runs at batch 1 with one iteration per phase on the CPU;
``--paper-channels-last`` adds its channels_last variants. With CUDA, the same is measured on the GPU as well
(``"gpu": null`` otherwise).
"""

import argparse
import dataclasses
import json
import os
import platform
import time

import numpy as np

from mgan_runtime.sysinfo import cpu_info, retain_freed_memory


def _sync(device):
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(config_name, batch, variants, iters, warmup, device):
    """Phase times (median seconds) of each variant (precision, channels_last)."""
    import torch

    from mgan_training import train as training_loop

    G_cfg, D_cfg, base = training_loop.CONFIGS[config_name]
    ds = training_loop.open_dataset("procedural", G_cfg.resolution, 0)
    real = torch.from_numpy(np.stack([ds[i] for i in range(batch)]))
    runs = []
    for precision, cl in variants:
        cfg = dataclasses.replace(base, batch=batch, precision=precision, channels_last=cl)
        tr = training_loop.Trainer(G_cfg, D_cfg, cfg, device=device)
        runs.append({"trainer": tr, "precision": precision, "channels_last": cl,
                     "times": {p: [] for p in training_loop.Trainer.PHASES}})
    for r in runs:
        for _ in range(warmup):
            for p in training_loop.Trainer.PHASES:
                r["trainer"].run_phase(p, real)
    _sync(device)
    for _ in range(iters):
        for r in runs:
            for p in training_loop.Trainer.PHASES:
                _sync(device)
                t0 = time.perf_counter()
                r["trainer"].run_phase(p, real)
                _sync(device)
                r["times"][p].append(time.perf_counter() - t0)
    out = []
    for r in runs:
        cfg = r["trainer"].config
        ph = {p: float(np.median(v)) for p, v in r["times"].items()}
        step = ph["G_main"] + ph["D_main"] + ph["G_pl"] / cfg.pl_interval + ph["D_r1"] / cfg.r1_interval
        out.append({
            "config": config_name,
            "device": str(device),
            "batch": batch,
            "precision": r["precision"],
            "channels_last": r["channels_last"],
            "fused_modconv": cfg.fused_modconv,
            "phase_ms": {p: round(v * 1000, 1) for p, v in ph.items()},
            "iters": iters,
            "warmup": warmup,
            "step_s": round(step, 4),
            "imgs_per_s": round(batch / step, 3),
        })
        del r["trainer"]
    return out


def data_cost(resolution, n=8):
    from mgan_training.train import open_dataset
    ds = open_dataset("procedural", resolution, 0)
    ds[10_000]
    t0 = time.perf_counter()
    for i in range(n):
        ds[i]
    return (time.perf_counter() - t0) / n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="small,paper")
    ap.add_argument("--iters", type=int, default=2, help="timed iterations per phase (small config)")
    ap.add_argument("--paper-iters", type=int, default=1, help="timed iterations per phase (paper, CPU)")
    ap.add_argument("--small-batch", type=int, default=8)
    ap.add_argument("--paper-batch", type=int, default=1,
                    help="CPU batch of the paper config (1 keeps the bench short)")
    ap.add_argument("--paper-channels-last", action="store_true",
                    help="also time channels_last for the paper config on the CPU (slow)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--no-gpu", action="store_true")
    ap.add_argument("--allocator", choices=("retain", "system"), default="retain",
                    help="retain (what mgan-train does): glibc keeps freed memory for reuse; "
                         "system: glibc's defaults")
    args = ap.parse_args()

    import torch
    if args.threads:
        torch.set_num_threads(args.threads)
    allocator = retain_freed_memory() if args.allocator == "retain" else "system allocator"
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    cpu = torch.device("cpu")
    results = []
    for name in [c for c in args.configs.split(",") if c]:
        if name == "paper":
            variants = [("fp32", False), ("bf16", False)]
            if args.paper_channels_last:
                variants += [("fp32", True), ("bf16", True)]
            results += measure(name, args.paper_batch, variants, args.paper_iters, 0, cpu)
        else:
            variants = [("fp32", False), ("bf16", False), ("fp32", True), ("bf16", True)]
            batch = args.small_batch if name.startswith("small") else 4
            results += measure(name, batch, variants, args.iters, 1, cpu)
    gpu = None
    if torch.cuda.is_available() and not args.no_gpu:
        dev = torch.device("cuda", 0)
        gpu = {"name": torch.cuda.get_device_name(dev), "results": []}
        for name, batch in (("small", 32), ("paper", 16)):
            v = [("fp32", False), ("bf16", False), ("fp32", True), ("bf16", True)]
            gpu["results"] += measure(name, batch, v, 5, 2, dev)
        gpu["peak_mem_gb"] = round(torch.cuda.max_memory_allocated(dev) / 2**30, 2)
    report = {
        "bench": "mgan-train step speed (G main + D main + amortized path-length and R1)",
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or None,
            "cpu": cpu_info(),
            "cpu_count": os.cpu_count(),
            "torch": str(torch.__version__),
            "torch_threads": torch.get_num_threads(),
            "allocator": allocator,
            "loadavg_start": [round(x, 2) for x in load0],
            "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        },
        "data_s_per_image": {"procedural_256": round(data_cost(256), 4)},
        "cpu": results,
        "gpu": gpu,
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
