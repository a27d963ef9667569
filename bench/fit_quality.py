"""Fitting quality against ground truth: GAN prior vs per-pixel baseline; prints JSON.

    python bench/fit_quality.py [--model CKPT] [--iters 2000] [--refine N] [--vgg FILE] [--pictures DIR]
    python bench/fit_quality.py --feature-views 3 --no-baseline --vgg FILE   # the cheaper schedule
    python bench/fit_quality.py --merge A.json B.json
    python bench/fit_quality.py --study fallback      # effect of the weight-free feature term

Benchmark: materials not used to train the model, procedural (one per family of
``mgan_training.procedural``, from benchmark seeds ``[0x4D47, 0xB3, i]``, which the training
data never draws: it seeds items with ``[seed, index]``) and the shared CC0 library's materials
that the default model's training leaves out (``models/default/HELDOUT.csv``, rows whose use says
"fit quality": ambientCG, Poly Haven and 3dtextures maps converted by ``load_maps``; or
``--library source/name,...``), rendered at the real
3x3 geometry of ``../shared/data/captures/yellow_box`` (its calibration JSON: camera and light
positions, light power, image size). Each is fitted with views 0-6 and evaluated on views 7-8
(held-out RMSE, gamma space) and on the maps (RMSE of albedo, normal (n+1)/2, roughness,
specular), with ``--prior gan`` (latent fit through the model), with ``--refine N`` also
"gan+refine" (that fit, then N iterations of ``mgan-fit``'s refinement: the regularized
``fitting.refine_config`` or the plain pixel loss, chosen by a held-back fitted view as ``mgan-fit``
does; with ``--plain-refine`` also both, "gan+refine-regularized" and "gan+refine-plain"),
and ``--prior none`` (per-pixel Adam, the classic baseline, with the same loss and
``--iters`` + N iterations) in the same run. The real yellow_box capture is fitted the same way
(held-out RMSE only: it has no ground truth).

``--feature-views K`` also fits "gan-fvK", the latent fit with ``mgan-fit``'s opt-in cheaper
schedule (the feature loss of K views per iteration, in turn), from the same starts, and reports
``feature_views_over_exact``: its mean held-out and map RMSE over the exact loss's "gan" (kept
only if the held-out ratio is at most 1.03). ``--no-baseline`` leaves out the per-pixel fits.

``--pictures DIR`` writes one sheet per material (held-out photos, then ground truth and each
method's maps with its held-out renders). ``--merge A.json B.json`` combines runs over disjoint
materials with the same model and setup (for example one process per core).

Target (with the default model): mean held-out RMSE and mean map RMSE of the GAN prior each at
most 0.8 times the per-pixel baseline's ("target.met" per method). The default model's figures
are in ``models/default/fit-quality/fit_quality.json``. ``--model`` defaults to ``models/default/``.

``--study fallback`` needs no model: with a small random generator it fits synthetic captures
(targets inside the generator's range) and, per pixel, the bundled metalplates006 material, with
the feature term off and with the weight-free pyramid term at several weights, and reports the
held-out RMSE of each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from mgan_runtime import maps as svbrdf_maps
from mgan_runtime.capture import Capture, grid_views, load_capture
from mgan_runtime.errors import MganError
from mgan_runtime.fileio import write_image
from mgan_runtime.mapio import load_maps
from mgan_runtime.metrics import rmse
from mgan_runtime.render import render_flash as np_render
from mgan_runtime.sysinfo import cpu_info
from mgan_training import fit as fitting
from mgan_training.vgg import PyramidFeatures, load_feature_extractor

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
YELLOW_BOX = SHARED / "captures" / "yellow_box"
LIBRARY = SHARED / "materials"
HELDOUT_CSV = REPO / "models" / "default" / "HELDOUT.csv"
BENCH_SEED = (0x4D47, 0xB3)
FIT_VIEWS = list(range(7))
HOLDOUT = [7, 8]


def yellow_box_geometry() -> dict:
    d = json.loads((YELLOW_BOX / "optim_latent_256.json").read_text())
    cam = np.array(d["camera_pos"], np.float64)
    return {"camera_pos": cam, "light_pos": np.array(d.get("light_pos", cam), np.float64),
            "light_power": np.broadcast_to(np.array(d["light_pow"], np.float64), (3,)).copy(),
            "image_size": float(d["im_size"])}


def heldout_library(csv_path: Path = HELDOUT_CSV, use: str = "fit quality") -> list[str]:
    """``source/material`` of the held-out library materials whose use names ``use``."""
    import csv
    if not csv_path.is_file():
        return []
    with open(csv_path, newline="", encoding="utf-8") as f:
        return [f"{r['source']}/{r['material']}" for r in csv.DictReader(f)
                if use in r.get("use", "")]


def materials(resolution: int, n_proc: int, library: list[str]) -> list[tuple[str, np.ndarray]]:
    from mgan_training import procedural
    out = []
    fams = procedural.FAMILIES
    for i in range(n_proc):
        fam = fams[i % len(fams)]
        maps = procedural.sample_material(resolution, [*BENCH_SEED, i], fam)
        out.append((f"procedural/{fam}-{i}", maps))
    for name in library:
        path = LIBRARY / name
        if not path.is_dir():
            print(f"fit_quality: library material {name} not found, skipped", file=sys.stderr)
            continue
        out.append((name, load_maps(path, resolution)))
    return out


def render_capture(maps: np.ndarray, geo: dict) -> Capture:
    imgs = np_render(maps, geo["camera_pos"], geo["light_pos"], geo["light_power"], geo["image_size"])
    return Capture(imgs, geo["camera_pos"], geo["light_pos"], geo["light_power"], geo["image_size"])


def heldout_rmse(maps, cap: Capture, clamps) -> float:
    hold = cap.select(HOLDOUT)
    r = np_render(maps, hold.camera_pos, hold.light_pos, hold.light_power, hold.image_size,
                  clamps=clamps)
    return rmse(r, hold.images)


def fit_both(cap: Capture, ctx: dict) -> dict:
    views = fitting.Views.from_capture(cap.select(FIT_VIEWS), ctx["device"])
    out = {}
    t = time.perf_counter()
    r = fitting.fit_latent(ctx["G"], views, ctx["fit_cfg"], ctx["extractor"], ctx["starts"])
    out["gan"] = {"maps": r.maps, "seconds": time.perf_counter() - t, "start": r.start,
                  "status": r.status}
    if ctx["refine"]:
        # mgan-fit's refinement (fitting.refine_config: pulled toward the latent's maps and, where no
        # fitted highlight was seen, toward the seen specular behaviour); with --plain-refine
        # also the pixel loss alone, as before
        reg = fitting.refine_config(ctx["refine"])
        cfg, choice = fitting.choose_refinement(views, r.maps, reg)           # as mgan-fit
        chosen = choice["chosen"]
        variants = [("gan+refine", cfg, choice["seconds"])]
        if ctx.get("plain_refine"):
            plain = fitting.plain_refinement(reg)
            variants += [("gan+refine-regularized", reg, 0.0), ("gan+refine-plain", plain, 0.0)]
        for name, cfg, extra in variants:
            t = time.perf_counter()
            rr = fitting.fit_pixels(views, cfg, None, r.maps, stage="refine")
            out[name] = {"maps": rr.maps, "status": rr.status,
                         "seconds": out["gan"]["seconds"] + extra + time.perf_counter() - t,
                         **({"chosen": chosen} if name == "gan+refine" else {})}
    k = ctx["feature_views"]
    if k:
        # the opt-in cheaper schedule (mgan-fit --feature-views K) from the same starts
        t = time.perf_counter()
        rk = fitting.fit_latent(ctx["G"], views, dataclasses.replace(ctx["fit_cfg"], feature_views=k),
                          ctx["extractor"], ctx["starts"])
        out[f"gan-fv{k}"] = {"maps": rk.maps, "seconds": time.perf_counter() - t,
                             "start": rk.start, "status": rk.status}
    if ctx["baseline"]:
        t = time.perf_counter()
        p = fitting.fit_pixels(views, ctx["pixel_cfg"], ctx["extractor"])
        out["none"] = {"maps": p.maps, "seconds": time.perf_counter() - t, "status": p.status}
    return out


def _mean(rows, key, sub=None):
    vals = [(r[key][sub] if sub else r[key]) for r in rows]
    return float(np.mean(vals)) if vals else None


def benchmark(args) -> dict:
    from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
    from mgan_training.fit_cli import resolve_model_path

    device = fitting.resolve_device(args.device)
    model_path = resolve_model_path(args.model)
    ckpt = load_checkpoint(model_path)
    G = generator_from_checkpoint(ckpt, source=str(model_path)).to(device).eval().requires_grad_(False)
    res = G.config.resolution
    extractor = load_feature_extractor(args.vgg)
    # as mgan-fit: bf16 only where native and measured faster on this model and loss
    probe = fitting.precision_probe(G, extractor, device) if args.precision == "auto" else None
    precision = fitting.resolve_precision(args.precision, device, res, probe)
    starts = fitting.initial_latents(G, ckpt.get("latents"), seed=0)
    ctx = {"device": device, "G": G, "extractor": extractor, "starts": starts,
           "fit_cfg": fitting.FitConfig(iterations=args.iters, precision=precision,
                                  select_iterations=min(80, max(1, args.iters // 4))),
           "pixel_cfg": fitting.PixelFitConfig(iterations=args.iters + args.refine, precision=precision),
           "refine": args.refine, "plain_refine": args.plain_refine,
           "feature_views": args.feature_views, "baseline": not args.no_baseline}
    geo = yellow_box_geometry()
    n_proc = args.procedural
    library = [a for a in args.library.split(",") if a] if args.library is not None \
        else heldout_library()
    rows = []
    t0 = time.perf_counter()
    for name, gt in materials(res, n_proc, library):
        cap = render_capture(gt, geo)
        fits = fit_both(cap, ctx)
        row = {"material": name}
        for prior, f in fits.items():
            row[prior] = {"heldout_rmse": heldout_rmse(f["maps"], cap, svbrdf_maps.FULL_RANGE),
                          "map_rmse": fitting.map_rmse(f["maps"], gt), "seconds": f["seconds"],
                          "status": f["status"], **({"start": f["start"]} if "start" in f else {}),
                          **({"chosen": f["chosen"]} if "chosen" in f else {})}
        rows.append(row)
        if args.pictures:
            save_sheet(Path(args.pictures) / f"{name.replace('/', '_')}.jpg",
                       [gt] + [f["maps"] for f in fits.values()], cap)
        print(json.dumps({"material": name, **{p: {"heldout": row[p]["heldout_rmse"],
                                                   "map": row[p]["map_rmse"]["mean"]}
                                               for p in fits}}), file=sys.stderr, flush=True)
    real = {}
    if not args.skip_real and YELLOW_BOX.is_dir():
        cap = load_capture(YELLOW_BOX, res)
        fits = fit_both(cap, ctx)
        real = {p: {"heldout_rmse": heldout_rmse(f["maps"], cap, svbrdf_maps.FULL_RANGE),
                    "seconds": f["seconds"]}
                for p, f in fits.items()}
        real["capture"] = str(YELLOW_BOX)
        if args.pictures:
            save_sheet(Path(args.pictures) / "yellow_box.jpg", [f["maps"] for f in fits.values()], cap)
        real["methods"] = list(fits)
    return {
        "benchmark": "fit_quality",
        "model": {"path": str(model_path), "kimg": float(ckpt.get("kimg", 0.0)),
                  "config": G.config.to_dict()},
        "features": {"kind": getattr(extractor, "kind", "none"), "source": getattr(extractor, "source", "")},
        "setup": {"geometry": "yellow_box calibration (optim_latent_256.json), 9 views",
                  "fitted_views": FIT_VIEWS, "holdout_views": HOLDOUT, "iterations": args.iters,
                  "refine_iterations": args.refine, "baseline_iterations": args.iters + args.refine,
                  "feature_views": args.feature_views,
                  "resolution": res, "precision": precision, "device": str(device),
                  "procedural_seeds": f"[{BENCH_SEED[0]}, {BENCH_SEED[1]}, i]",
                  "map_rmse": "RMSE of the encoded map images: albedo, normal (n+1)/2, roughness, specular"},
        "materials": rows,
        **summarize(rows),
        "real_capture": real,
        "seconds": time.perf_counter() - t0,
    }


def save_sheet(path: Path, maps: list[np.ndarray], cap: Capture) -> None:
    """Rows: the held-out photos (left blank under the map columns), then per material its
    maps and its renders of the held-out views (same order as the JSON's methods; with ground
    truth first for synthetic materials)."""
    from mgan_runtime.mapio import maps_to_images
    from mgan_runtime.preview import image_grid
    hold = cap.select(HOLDOUT)
    blank = np.ones_like(hold.images[0])
    rows = [[blank] * 4 + list(hold.images)]
    for m in maps:
        imgs = maps_to_images(m)
        r = np_render(m, hold.camera_pos, hold.light_pos, hold.light_power, hold.image_size,
                      clamps=svbrdf_maps.FULL_RANGE)
        rows.append([imgs[k] for k in ("albedo", "normal", "roughness", "specular")] + list(r))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, image_grid(rows, pad=2, fill=1.0))


def summarize(rows: list[dict]) -> dict:
    """Means per method over the materials, ratios to the per-pixel baseline, the target."""
    methods = [k for k in rows[0] if k != "material"] if rows else []
    means = {}
    for prior in methods:
        pr = [r[prior] for r in rows]
        means[prior] = {"heldout_rmse": _mean(pr, "heldout_rmse"),
                        "map_rmse": {k: _mean(pr, "map_rmse", k) for k in
                                     ("albedo", "normal", "roughness", "specular", "mean")}}
    def ratios(base):
        return {m: {"heldout_rmse": means[m]["heldout_rmse"] / means[base]["heldout_rmse"],
                    "map_rmse": means[m]["map_rmse"]["mean"] / means[base]["map_rmse"]["mean"]}
                for m in methods if m != base} if base in methods else {}
    ratio = ratios("none")
    out = {"num_materials": len(rows), "mean": means, "ratio_gan_over_none": ratio,
           "target": {"ratio_at_most": 0.8,
                      "met": {m: r["heldout_rmse"] <= 0.8 and r["map_rmse"] <= 0.8
                              for m, r in ratio.items()}}}
    cheaper = [m for m in methods if m.startswith("gan-fv")]
    if cheaper and "gan" in methods:
        # the rule for the cheaper schedule: held-out error within 3 % of the exact loss
        exact = ratios("gan")
        out["feature_views_over_exact"] = {
            m: {**exact[m], "within_3_percent": exact[m]["heldout_rmse"] <= 1.03} for m in cheaper}
    return out


def merge(paths: list[str]) -> dict:
    """One result from runs over disjoint material sets (same model and setup), e.g. two
    processes of one thread each on a 2-core machine."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    first = parts[0]
    for p, part in zip(paths, parts):
        for key in ("model", "setup", "features"):
            if part.get(key) != first.get(key):
                raise MganError(f"--merge: {p} has another {key} than {paths[0]}")
    rows = [r for part in parts for r in part["materials"]]
    names = [r["material"] for r in rows]
    if len(set(names)) != len(names):
        raise MganError("--merge: a material appears in more than one run")
    real = next((part["real_capture"] for part in parts if part.get("real_capture")), {})
    return {**{k: first[k] for k in ("benchmark", "model", "features", "setup")},
            "materials": rows, **summarize(rows), "real_capture": real,
            "seconds": sum(part["seconds"] for part in parts), "merged_from": paths}


# ---------------------------------------------------------------------------------------------
# The fallback study


def fallback_study(args) -> dict:
    """Held-out RMSE with the feature term off and with the pyramid term at several weights."""
    weights = [float(w) for w in args.weights.split(",")]
    from mgan_training.networks import toy_generator
    G = toy_generator()
    pos = grid_views()
    net = PyramidFeatures()
    gan_rows = []
    for seed in range(args.targets):
        g = torch.Generator().manual_seed(100 + seed)
        mean = fitting.mean_latent(G)
        with torch.no_grad():
            w = G.mapping(torch.randn(1, G.config.z_dim, generator=g))[:, None]
            code = fitting.LatentCode(mean.w_plus + 0.6 * (w - mean.w_plus),
                                      G.make_noise(1, "random", generator=g))
            maps = G.synthesis(code.w_plus, code.noise)[0].numpy()
        cap = render_capture(maps, {"camera_pos": pos, "light_pos": pos, "light_power": np.full(3, 1500.0),
                                    "image_size": 6.848})
        views = fitting.Views.from_capture(cap.select(FIT_VIEWS))
        row = {"target": seed}
        for fw in weights:
            r = fitting.fit_latent(G, views, fitting.FitConfig(iterations=args.iters, feature_weight=fw), net,
                             {"mean": mean})
            row[f"w={fw:g}"] = {"heldout_rmse": heldout_rmse(r.maps, cap, svbrdf_maps.FULL_RANGE),
                                "map_rmse": fitting.map_rmse(r.maps, svbrdf_maps.clamp(maps))["mean"]}
        gan_rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    # per pixel on the bundled example (a real material, not in any generator's range)
    ex = REPO / "examples" / "metalplates006"
    res = args.pixel_resolution
    cap = load_capture(ex, res)
    gt = load_maps(ex / "maps", res)
    views = fitting.Views.from_capture(cap.select(FIT_VIEWS))
    px = {}
    for fw in weights:
        r = fitting.fit_pixels(views, fitting.PixelFitConfig(iterations=args.iters, feature_weight=fw), net)
        px[f"w={fw:g}"] = {"heldout_rmse": heldout_rmse(r.maps, cap, svbrdf_maps.FULL_RANGE),
                           "map_rmse": fitting.map_rmse(r.maps, gt)["mean"]}
    mean = {k: {m: float(np.mean([row[k][m] for row in gan_rows])) for m in ("heldout_rmse", "map_rmse")}
            for k in gan_rows[0] if k != "target"}
    return {"study": "fallback feature term (weight-free pyramid) vs none",
            "gan_small_random_generator": {"iterations": args.iters, "resolution": 32,
                                           "targets": gan_rows, "mean": mean},
            "per_pixel_metalplates006": {"iterations": args.iters, "resolution": res, **px}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", help="checkpoint (default models/default/)")
    p.add_argument("--iters", type=int, default=2000)
    p.add_argument("--procedural", type=int, default=11,
                   help="procedural materials (default: one per family)")
    p.add_argument("--library", help="comma-separated source/material of the shared library "
                   "(default: the fit-quality rows of models/default/HELDOUT.csv)")
    p.add_argument("--vgg", help="VGG-19 weights (else MGAN_VGG, hub cache, or the fallback)")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--refine", type=int, default=0, metavar="N",
                   help="also report 'gan+refine': the latent fit then mgan-fit's refinement "
                   "of N iterations (regularized or plain, chosen by a held-back view in two runs "
                   "of N/3 more; the baseline gets iters + N)")
    p.add_argument("--plain-refine", action="store_true", help="with --refine: also both "
                   "refinements without the choice (gan+refine-regularized, gan+refine-plain)")
    p.add_argument("--feature-views", type=int, default=0, metavar="K",
                   help="also report 'gan-fvK': the latent fit with mgan-fit's opt-in cheaper "
                   "schedule --feature-views K, from the same starts, and its ratio to the exact "
                   "loss's 'gan' (the issue's rule: held-out RMSE within 3 %%)")
    p.add_argument("--no-baseline", action="store_true",
                   help="leave out the per-pixel baseline ('none')")
    p.add_argument("--skip-real", action="store_true", help="leave out the yellow_box capture")
    p.add_argument("--pictures", metavar="DIR", help="write one sheet per material here: "
                   "held-out photos, then maps and held-out renders of each method")
    p.add_argument("--merge", nargs="+", metavar="JSON", help="combine the JSON of runs over "
                   "disjoint materials (same model and setup) instead of running")
    p.add_argument("--study", choices=("fallback",), help="run a study instead of the benchmark")
    p.add_argument("--targets", type=int, default=4, help="fallback study: synthetic targets")
    p.add_argument("--weights", default="0,0.5,2", help="fallback study: feature weights")
    p.add_argument("--pixel-resolution", type=int, default=64, help="fallback study: per-pixel size")
    p.add_argument("--json", help="also write the JSON here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.merge:
            out = merge(args.merge)
        else:
            out = fallback_study(args) if args.study == "fallback" else benchmark(args)
    except MganError as e:
        print(f"fit_quality: error: {e}", file=sys.stderr)
        return 2
    out["loadavg"] = [round(x, 2) for x in os.getloadavg()]
    out["cpu"] = cpu_info()
    text = json.dumps(out, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
