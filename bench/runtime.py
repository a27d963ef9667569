"""Runtime speed: synthesis through onnxruntime vs torch eager, in the same run. Prints JSON.

    python bench/runtime.py [--bundle DIR] [--batches 1,8] [--repeats 3] [--repeats-large 2]
                            [--install-size] [--render]
    python bench/runtime.py --cli [--cli-repeats 7] [--cli-bundle models/default/bundle]

The paper-size generator (256 px, 30M parameters) with random weights (seed 0) is exported
with ``mgan_export.export_bundle`` (into ``--bundle`` when given, reused there on later runs if
its ``model_sha256`` matches). Every variant gets the same W+ and noise; variants are run in
turn for each repeat (interleaved) so that machine load affects all alike; the median and the
minimum of the repeats are reported in ms, after one warm-up call at batch 1.

Variants: torch eager fp32 (fused modulated conv, the training default, and unfused, the form
the graph has), torch bf16 autocast (extra line), onnxruntime at the graph optimization levels
basic / extended / all, with 1 thread, the default thread count and without spin-waiting, and
with ``--baked`` the experimental "baked" synthesis (styles and demodulation of the fixed latent
folded into constant weights, noise the only input; batch 1 only; it did not beat the plain
graph here, so the exporter does not offer it).

``--install-size`` creates a temporary venv and ``pip install``s the distribution without
extras (no torch) and reports the size of its site-packages. ``--render`` times
``mgan-render LATENT.npz --model BUNDLE`` (maps and 9 views) with its peak memory, when that
command takes a latent.

``--cli`` (no torch, nothing exported) times the command line a user waits for:
``mgan-render LATENT.npz --model BUNDLE --views grid3x3`` with the default bundle (its
``mean`` latent; maps, 16-bit maps and 9 views written), against ``python -c pass`` (the
interpreter's own start) and ``python -c "import mgan_runtime.cli"`` in the same run,
interleaved, median and minimum of ``--cli-repeats`` runs, with the CPU model, its ISA flags
and the load average.
"""

import argparse
import functools
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mgan_runtime.sysinfo import cpu_info

REPO = Path(__file__).resolve().parents[1]


def loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def dir_size_mb(path):
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            p = os.path.join(root, f)
            if not os.path.islink(p):
                total += os.path.getsize(p)
    return total / 2**20


def stats(ts):
    return {"median_ms": round(1e3 * float(np.median(ts)), 1), "min_ms": round(1e3 * min(ts), 1),
            "runs": len(ts)}


def ort_session(path, level="all", threads=0, spin=True):
    import onnxruntime as ort
    levels = {"basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
              "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
    so = ort.SessionOptions()
    so.graph_optimization_level = levels[level]
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def baked_synthesis_onnx(G, w_plus, path):
    """Experiment: the synthesis of one fixed W+ at batch 1 with the styles and demodulation
    folded into constant conv weights (noise the only input), written to ``path``. Returns
    its max abs error vs torch eager on one random-noise draw."""
    import io
    import warnings

    import torch
    from torch import nn
    from torch.nn import functional

    from mgan_export.onnx_export import parity_inputs
    from mgan_runtime.latent import noise_name
    from mgan_training.layers import (
        DEMOD_EPS,
        LRELU_GAIN,
        LRELU_SLOPE,
        fir_filter,
        fir_upsample_2x,
    )

    class BakedConv(nn.Module):
        def __init__(self, layer, w):  # w [w_dim]
            super().__init__()
            styles = layer.affine(w[None])[0]  # [I]
            wt = layer.weight * layer.weight_gain * styles[None, :, None, None]  # [O, I, k, k]
            if layer.demodulate:
                wt = wt * torch.rsqrt(wt.square().sum(dim=(1, 2, 3), keepdim=True) + DEMOD_EPS)
            if layer.up:  # conv_transpose layout [I, O, k, k], spatially flipped
                wt = wt.flip(2, 3).transpose(0, 1)
                self.register_buffer("fir", layer.fir.clone())
                self.fir_pad = layer._fir_pad
            self.register_buffer("weight", wt.contiguous())
            self.register_buffer("bias", layer.bias.clone()[None, :, None, None])
            self.noise_strength = float(layer.noise_strength) if layer.add_noise else None
            self.up, self.pad = layer.up, layer.kernel_size // 2
            self.lrelu = layer.activation == "lrelu"

        def forward(self, x, noise=None):
            if self.up:
                x = fir_filter(functional.conv_transpose2d(x, self.weight, stride=2), self.fir, self.fir_pad)
            else:
                x = functional.conv2d(x, self.weight, padding=self.pad)
            if noise is not None and self.noise_strength is not None:
                x = x + noise * self.noise_strength
            x = x + self.bias
            return functional.leaky_relu(x, LRELU_SLOPE) * LRELU_GAIN if self.lrelu else x

    class BakedSynthesis(nn.Module):
        def __init__(self):
            super().__init__()
            syn, w = G.synthesis, w_plus[0]
            self.layers = nn.ModuleList(BakedConv(m, w[i]) for i, m in enumerate(syn.layers))
            self.torgbs = nn.ModuleList(BakedConv(m, w[2 * k + 1])
                                        for k, m in enumerate(syn.torgbs))
            self.const, self.skip_fir = syn.const, syn.skip_fir

        def forward(self, *noise):
            x, img = self.const, None
            for idx, layer in enumerate(self.layers):
                x = layer(x, noise[idx])
                if idx % 2 == 0:
                    y = self.torgbs[idx // 2](x)
                    img = y if img is None else y + fir_upsample_2x(img, self.skip_fir)
            return img

    cfg = G.config
    names = [noise_name(i) for i in range(cfg.num_layers)]
    with torch.no_grad():
        m = BakedSynthesis()
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(m, tuple(torch.zeros(s) for s in cfg.noise_shapes), buf,
                              dynamo=False, opset_version=17, input_names=names,
                              output_names=["maps"])
        Path(path).write_bytes(buf.getvalue())
        x = parity_inputs(cfg, 1, 0)
        ref = G.synthesis(w_plus, [torch.from_numpy(x[n]) for n in names]).numpy()
    got = ort_session(path).run(None, {n: x[n] for n in names})[0]
    return float(np.abs(got - ref).max())


def interleaved(fns, repeats, warmup):
    """{name: [seconds]} running every fn once per repeat, in turn."""
    if warmup:
        for f in fns.values():
            f()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return ts


def get_bundle(G, bundle_dir):
    from mgan_export.onnx_export import export_bundle
    from mgan_runtime.model import read_manifest
    from mgan_training.digest import weights_digest
    digest = weights_digest(G.state_dict())
    if bundle_dir and (Path(bundle_dir) / "manifest.json").is_file():
        man = read_manifest(bundle_dir)
        if man["model_sha256"] == digest:
            return Path(bundle_dir), man, None
    t0 = time.perf_counter()
    man = export_bundle(G, bundle_dir, name="bench-256", force=True)
    return Path(bundle_dir), man, time.perf_counter() - t0


def install_size():
    tmp = Path(tempfile.mkdtemp(prefix="mgan-venv-"))
    try:
        subprocess.run([sys.executable, "-m", "venv", str(tmp / "venv")], check=True)
        py = tmp / "venv" / "bin" / "python"
        base = dir_size_mb(next((tmp / "venv" / "lib").glob("python*/site-packages")))
        t0 = time.perf_counter()
        subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                        str(REPO)], check=True)
        took = time.perf_counter() - t0
        site = next((tmp / "venv" / "lib").glob("python*/site-packages"))
        pkgs = {}
        for p in site.iterdir():
            if p.is_dir() and not p.name.endswith((".dist-info", "__pycache__")):
                pkgs[p.name] = round(dir_size_mb(p), 1)
        has_torch = (site / "torch").exists()
        total = dir_size_mb(site)
        return {"site_packages_mb": round(total, 1),
                "without_pip_setuptools_mb": round(total - base, 1),
                "largest": dict(sorted(pkgs.items(), key=lambda kv: -kv[1])[:8]),
                "torch_installed": has_torch, "install_s": round(took, 1)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def render_end_to_end(bundle, man):
    """Wall time and peak RSS of ``mgan-render LATENT.npz --model BUNDLE`` (if supported)."""
    exe = Path(sys.executable).parent / "mgan-render"
    help_text = subprocess.run([str(exe), "--help"], capture_output=True, text=True).stdout
    if "--model" not in help_text:
        return {"wall_s": None, "peak_mb": None,
                "note": "mgan-render does not take a latent and --model yet"}
    from mgan_runtime.latent import save_latent
    from mgan_runtime.model import Model
    tmp = Path(tempfile.mkdtemp(prefix="mgan-render-"))
    try:
        lat = Model.load(bundle).initial_latent("mean")
        save_latent(tmp / "latent.npz", lat)
        cmd = [str(exe), str(tmp / "latent.npz"), "--model", str(bundle), "--out",
               str(tmp / "out"), "--views", "grid3x3", "-q"]
        wrapper = ("import resource, subprocess, sys, time\n"
                   "t = time.perf_counter(); r = subprocess.run(sys.argv[1:])\n"
                   "print(time.perf_counter() - t, r.returncode,"
                   " resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n")
        out = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True,
                             text=True)
        wall, rc, rss_kb = out.stdout.split()[-3:]
        return {"wall_s": round(float(wall), 3), "peak_mb": round(int(rss_kb) / 1024, 1),
                "returncode": int(rc), "command": " ".join(cmd[1:])}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def cli_wall_times(bundle, repeats):
    """Wall time of ``mgan-render LATENT.npz`` vs ``python -c pass`` (see the docstring)."""
    exe = Path(sys.executable).parent / "mgan-render"
    tmp = Path(tempfile.mkdtemp(prefix="mgan-cli-"))
    try:
        from mgan_runtime.latent import save_latent
        from mgan_runtime.model import Model
        save_latent(tmp / "latent.npz", Model.load(bundle).initial_latent("mean"))
        render = [str(exe), str(tmp / "latent.npz"), "--model", str(bundle), "--out", None,
                  "--views", "grid3x3", "-q"]
        cmds = {"python_pass": [sys.executable, "-c", "pass"],
                "import_mgan_runtime_cli": [sys.executable, "-c", "import mgan_runtime.cli"],
                "mgan_render_latent": render}
        ts = {k: [] for k in cmds}
        env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "0"}
        for i in range(repeats + 1):          # run 0 warms the page cache, not counted
            for k, cmd in cmds.items():
                cmd = [str(tmp / f"out{i}") if c is None else c for c in cmd]
                t0 = time.perf_counter()
                r = subprocess.run(cmd, capture_output=True, text=True, env=env)
                dt = time.perf_counter() - t0
                if r.returncode != 0:
                    raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()}")
                if i:
                    ts[k].append(dt)
        out = {k: {"median_s": round(float(np.median(v)), 3), "min_s": round(min(v), 3),
                   "runs": len(v)} for k, v in ts.items()}
        out["mgan_render_minus_python_s"] = round(
            out["mgan_render_latent"]["median_s"] - out["python_pass"]["median_s"], 3)
        out["command"] = " ".join(["mgan-render", "LATENT.npz", *render[2:4], "--out", "OUT",
                                   *render[6:]])
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=None, help="export into / reuse this folder")
    ap.add_argument("--batches", default="1,8", help="'' skips the synthesis timings")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs at batch 1")
    ap.add_argument("--repeats-large", type=int, default=2, help="timed runs at larger batches")
    ap.add_argument("--baked", action="store_true",
                    help="also time the experimental baked synthesis (styles folded; ~20 s more)")
    ap.add_argument("--install-size", action="store_true", help="measure the runtime install")
    ap.add_argument("--render", action="store_true", help="time mgan-render LATENT.npz")
    ap.add_argument("--cli", action="store_true",
                    help="only time mgan-render LATENT.npz with the default bundle against "
                    "python -c pass (no torch)")
    ap.add_argument("--cli-repeats", type=int, default=7, help="timed runs of --cli")
    ap.add_argument("--cli-bundle", default=str(REPO / "models" / "default" / "bundle"),
                    help="bundle of --cli (default: models/default/bundle)")
    args = ap.parse_args()
    if args.cli:
        res = {"machine": {"platform": platform.platform(), "cpu": cpu_info(),
                           "python": platform.python_version(), "loadavg_start": loadavg()},
               "cli": cli_wall_times(args.cli_bundle, args.cli_repeats)}
        res["machine"]["loadavg_end"] = loadavg()
        print(json.dumps(res, indent=2))
        return

    import onnxruntime as ort
    import torch

    from mgan_export.onnx_export import parity_inputs
    from mgan_runtime.latent import noise_name
    from mgan_training.networks import Generator, GeneratorConfig, count_parameters

    res = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "cpu": cpu_info(),
                       "torch_threads": torch.get_num_threads(),
                       "loadavg_start": loadavg()},
           "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__,
                        "python": platform.python_version()}}
    tmp = Path(tempfile.mkdtemp(prefix="mgan-bench-"))
    try:
        torch.manual_seed(0)
        G = Generator(GeneratorConfig()).eval().requires_grad_(False)
        cfg = G.config
        bundle, man, export_s = get_bundle(G, args.bundle or tmp / "bundle")
        res["model"] = {"resolution": cfg.resolution, "parameters": count_parameters(G),
                        "export_s": None if export_s is None else round(export_s, 1),
                        "parity": man["parity"]}
        names = [noise_name(i) for i in range(cfg.num_layers)]

        def inputs(b):
            x = parity_inputs(cfg, b, seed=7)
            with torch.no_grad():
                wp = G.mapping(torch.from_numpy(x["z_rows"])).reshape(b, cfg.num_ws, cfg.w_dim)
            return wp, [torch.from_numpy(x[n]) for n in names], {
                "w_plus": wp.numpy(), **{n: x[n] for n in names}}

        batches = [int(v) for v in args.batches.split(",") if v.strip()]
        if batches and batches[0] != 1:
            raise SystemExit("--batches must start with 1 (the best ORT options are chosen there)")
        syn = bundle / "synthesis.onnx"
        sessions = {} if not batches else {"ort_all": ort_session(syn, "all"),
                    "ort_extended": ort_session(syn, "extended"),
                    "ort_basic": ort_session(syn, "basic"),
                    "ort_all_1thread": ort_session(syn, "all", threads=1),
                    "ort_all_nospin": ort_session(syn, "all", spin=False)}
        if batches and args.baked:
            wp1, _, _ = inputs(1)
            res["model"]["baked_parity"] = baked_synthesis_onnx(G, wp1, tmp / "baked.onnx")
            baked_sess = ort_session(tmp / "baked.onnx", "all")

        def torch_fns(wp, noise, bf16=True):
            def run(fused, amp):
                def f():
                    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=amp):
                        G.synthesis(wp, noise, fused_modconv=fused)
                return f
            fns = {"torch_fp32_fused": run(True, False)}
            if bf16:  # batch 1 only: the extra lines would double the time at batch 8
                fns["torch_fp32_unfused"] = run(False, False)
                fns["torch_bf16_autocast"] = run(True, True)
            return fns

        res["synthesis"] = {}
        best_ort = None
        for b in batches:
            wp, noise, feeds = inputs(b)
            large = b > 1
            fns = torch_fns(wp, noise, bf16=not large)
            if not large:
                for k, s in sessions.items():
                    fns[k] = functools.partial(s.run, None, feeds)
                if args.baked:
                    baked_feeds = {n: feeds[n] for n in names}
                    fns["ort_baked_all"] = functools.partial(baked_sess.run, None, baked_feeds)
            else:
                fns[best_ort] = functools.partial(sessions[best_ort].run, None, feeds)
            ts = interleaved(fns, args.repeats_large if large else args.repeats,
                             warmup=not large)
            row = {k: stats(v) for k, v in ts.items()}
            if not large:
                best_ort = min((k for k in sessions), key=lambda k: row[k]["median_ms"])
            torch_best = min(row[k]["median_ms"] for k in ("torch_fp32_fused", "torch_fp32_unfused")
                             if k in row)
            row["ort_best"] = best_ort
            row["speedup_ort_best_vs_torch_fp32"] = round(
                torch_best / row[best_ort]["median_ms"], 2)
            if "ort_baked_all" in row:
                row["speedup_ort_baked_vs_torch_fp32"] = round(
                    torch_best / row["ort_baked_all"]["median_ms"], 2)
            row["loadavg_after"] = loadavg()
            res["synthesis"][f"batch_{b}"] = row
        res["render_end_to_end"] = (render_end_to_end(bundle, man) if args.render else
                                    {"wall_s": None, "peak_mb": None, "note": "pass --render"})
        res["runtime_install"] = install_size() if args.install_size else None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["machine"]["loadavg_end"] = loadavg()
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
