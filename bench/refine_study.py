"""Which per-pixel refinement after the latent fit generalizes to views it was not fitted to;
prints JSON.

    python bench/refine_study.py --fits out/fit_real [--captures yellow_box,bath_tile|quick|all]
                                 [--iters 500] [--configs NAME,...] [--threads 1]

Starts from the latent's maps of finished default-pipeline fits (``bench/fit_real.py --methods
gan`` writes them to ``FITS/<capture>/gan/run/<capture>/maps_latent``, or ``maps`` with
``--refine 0``), refines them on views 0-6 of the shared real capture with each configuration
below, and measures the held-out RMSE of views 7-8 (gamma space, the toolkit's numpy renderer,
as ``mgan-fit``'s report). Nothing here looks at views 7-8 to choose anything: the ``val-*``
configurations hold back one of the fitted views and keep the iterate where that view's error
is lowest, and the ``choose-*`` ones make ``mgan-fit``'s choice (that configuration or the
plain pixel loss, whichever renders the held-back view 6 better after a third of the
iterations; then the chosen one on all seven views). ``--trace`` adds the held-out RMSE every
25 iterations of the same run (for the table, not used by any choice), so where the held-out
error turns is visible. The clipped pixels of the photos are analysed at the latent's maps
(``clipped``). The CPU model and ISA are printed with the results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

FIT, HOLD = list(range(7)), [7, 8]

# name -> (PixelFitConfig overrides, validation view among the fitted ones or None)
CONFIGS = {
    "plain": ({}, None),
    "prior-0.1": ({"prior_weight": 0.1}, None),
    "prior-1": ({"prior_weight": 1.0}, None),
    "prior-10": ({"prior_weight": 10.0}, None),
    "smooth-4": ({"residual_scale": 4}, None),
    "smooth-8": ({"residual_scale": 8}, None),
    "smooth-16": ({"residual_scale": 16}, None),
    "prior-1-cover-0.1": ({"prior_weight": 1.0, "coverage_weight": 0.1}, None),
    "prior-1-cover-1": ({"prior_weight": 1.0, "coverage_weight": 1.0}, None),
    "cover-1": ({"coverage_weight": 1.0}, None),
    "cover-10": ({"coverage_weight": 10.0}, None),
    "cover-10-s0.05": ({"coverage_weight": 10.0, "coverage_sigma": 0.05}, None),
    "prior-1-cover-3": ({"prior_weight": 1.0, "coverage_weight": 3.0}, None),
    "prior-3-cover-1": ({"prior_weight": 3.0, "coverage_weight": 1.0}, None),
    "prior-0.3-cover-1": ({"prior_weight": 0.3, "coverage_weight": 1.0}, None),
    "prior-1-cover-1-s0.2": ({"prior_weight": 1.0, "coverage_weight": 1.0, "coverage_sigma": 0.2}, None),
    "prior-1-cover-1-s0.05": ({"prior_weight": 1.0, "coverage_weight": 1.0, "coverage_sigma": 0.05}, None),
    "prior-1-cover-10": ({"prior_weight": 1.0, "coverage_weight": 10.0}, None),
    "prior-1-cover-3-s0.05": ({"prior_weight": 1.0, "coverage_weight": 3.0, "coverage_sigma": 0.05}, None),
    "prior-0.3-cover-3": ({"prior_weight": 0.3, "coverage_weight": 3.0}, None),
    "prior-1-cover-3-g2": ({"prior_weight": 1.0, "coverage_weight": 3.0, "coverage_groups": 2}, None),
    "prior-1-cover-3-g4": ({"prior_weight": 1.0, "coverage_weight": 3.0, "coverage_groups": 4}, None),
    "prior-1-cover-3-g8": ({"prior_weight": 1.0, "coverage_weight": 3.0, "coverage_groups": 8}, None),
    "prior-1-cover-3-g16": ({"prior_weight": 1.0, "coverage_weight": 3.0, "coverage_groups": 16}, None),
    "prior-1-cover-10-g8": ({"prior_weight": 1.0, "coverage_weight": 10.0, "coverage_groups": 8}, None),
    # the prior per map (albedo, normal, roughness, specular): the normal freer than the rest
    "prior-1-cover-3-n0.1": ({"prior_weight": 1.0, "coverage_weight": 3.0,
                              "prior_map_weights": (1, 0.1, 1, 1)}, None),
    "prior-1-cover-3-n0": ({"prior_weight": 1.0, "coverage_weight": 3.0,
                            "prior_map_weights": (1, 0, 1, 1)}, None),
    "normal-only": ({"prior_weight": 1.0, "prior_map_weights": (100, 0, 100, 100)}, None),
    # mgan-fit's refinement: the configuration or the plain one, chosen on view 6 held back
    "choose-prior-1-cover-3": ({"prior_weight": 1.0, "coverage_weight": 3.0}, "choose"),
    "choose-prior-1-cover-3-n0": ({"prior_weight": 1.0, "coverage_weight": 3.0,
                                   "prior_map_weights": (1, 0, 1, 1)}, "choose"),
    "choose-normal-only": ({"prior_weight": 1.0, "prior_map_weights": (100, 0, 100, 100)},
                           "choose"),
    "val-last": ({}, "last"),
    "val-last-smooth-8": ({"residual_scale": 8}, "last"),
    "val-last-prior-1": ({"prior_weight": 1.0}, "last"),
}


def clipped_pixels(photos, renders, level: float = 0.98) -> dict:
    """How the clipped pixels of the photos (any channel >= ``level``) weigh in the fit's pixel
    loss, per role: their share of the pixels and of the squared error, and the mean signed
    error there (render - photo: below 0, the fitted highlight stays below the clipped one)."""
    import numpy as np

    out = {}
    for role, idx in (("fitted", FIT), ("holdout", HOLD)):
        ph, re = photos[idx].astype(np.float64), renders[idx].astype(np.float64)
        mask = np.broadcast_to((ph.max(axis=1, keepdims=True) >= level), ph.shape)
        err = (re - ph) ** 2
        out[role] = {"pixel_share": round(float(mask.mean()), 4),
                     "error_share": round(float(err[mask].sum() / err.sum()), 4),
                     "signed_error": round(float((re - ph)[mask].mean()), 4),
                     "rmse_clipped": round(float(np.sqrt(err[mask].mean())), 4),
                     "rmse_rest": round(float(np.sqrt(err[~mask].mean())), 4)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fits", required=True, help="bench/fit_real.py --out folder")
    p.add_argument("--captures", default="yellow_box,bath_tile")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--trace", action="store_true", help="also trace the held-out RMSE every 25 "
                   "iterations (a second run per configuration)")
    args = p.parse_args(argv)

    import numpy as np
    import torch
    from fit_real import QUICK, find_captures

    from mgan_runtime import maps as svbrdf_maps
    from mgan_runtime.capture import load_capture
    from mgan_runtime.mapio import load_maps
    from mgan_runtime.sysinfo import cpu_info
    from mgan_training import fit as fitting
    from mgan_training.fit.outputs import evaluate

    torch.set_num_threads(args.threads)
    clamps = svbrdf_maps.PAPER_CLAMPS
    rows = []
    found = find_captures()
    names = (list(found) if args.captures == "all" else list(QUICK) if args.captures == "quick"
             else args.captures.split(","))
    for name in names:
        cap_dir = found.get(name, Path(name))
        fit_dir = Path(args.fits) / name / "gan" / "run" / name
        # the latent's own maps: maps_latent/ when the fit was refined (mgan-fit's default)
        maps_dir = fit_dir / "maps_latent" if (fit_dir / "maps_latent").is_dir() else fit_dir / "maps"
        if not cap_dir.is_dir() or not maps_dir.is_dir():
            print(f"refine_study: {cap_dir} or {maps_dir} not found, skipped", file=sys.stderr)
            continue
        cap = load_capture(cap_dir, 256)
        start = load_maps(maps_dir / "16bit" if (maps_dir / "16bit").is_dir() else maps_dir)
        renders, m0 = evaluate(start, cap, FIT, HOLD, clamps)
        row = {"capture": name, "latent": {"heldout_rmse": m0["holdout"]["mean_rmse"],
                                           "fitted_rmse": m0["fitted"]["mean_rmse"]},
               "clipped": clipped_pixels(cap.images, renders)}
        hold_views = fitting.Views.from_capture(cap.select(HOLD))
        for cname in args.configs.split(","):
            over, val = CONFIGS[cname]
            cfg = fitting.PixelFitConfig(iterations=args.iters, lr=args.lr, feature_weight=0.0,
                                   clamps=clamps, **over)
            fit = FIT if val in (None, "choose") else FIT[:-1]
            views = fitting.Views.from_capture(cap.select(fit))
            t0 = time.perf_counter()
            choice = None
            if val == "choose":
                cfg, choice = fitting.choose_refinement(views, start, cfg)
                r = fitting.fit_pixels(views, cfg, None, start, stage=cname)
                kept, chosen, trace = r.maps, r.best_iteration, []
            elif val is None:
                # the held-out MSE through the run (a second, identical run: the first keeps the
                # maps of the lowest fitted-view MSE, as mgan-fit does, the second only traces)
                r = fitting.fit_pixels(views, cfg, None, start, stage=cname)
                kept, chosen = r.maps, r.best_iteration
                trace = fitting.fit_pixels(views, dataclasses.replace(cfg, validation_every=25), None,
                                     start, validation=hold_views).validation["history"] \
                    if args.trace else []
            else:
                vviews = fitting.Views.from_capture(cap.select([FIT[-1]]))
                r = fitting.fit_pixels(views, cfg, None, start, validation=vviews, stage=cname)
                trace = r.validation["history"]
                kept, chosen = r.maps, r.best_iteration
            _, m = evaluate(kept, cap, FIT, HOLD, clamps)
            row[cname] = {"heldout_rmse": m["holdout"]["mean_rmse"],
                          "fitted_rmse": m["fitted"]["mean_rmse"], "kept_iteration": chosen,
                          "seconds": round(time.perf_counter() - t0, 1),
                          **({"chosen": choice["chosen"]} if choice else {}),
                          # RMSE every few iterations: of the held-out views 7-8 (--trace), or
                          # of the held-back fitted view (val-* configurations)
                          "trace_views": "held-back view 6" if val == "last" else
                          "held-out views 7-8",
                          "trace_rmse": [[i, round(float(np.sqrt(v)), 5)] for i, v in trace]}
            brief = {k: v for k, v in row[cname].items() if not k.startswith("trace")}
            print(json.dumps({"capture": name, cname: brief}), file=sys.stderr, flush=True)
        rows.append(row)
    print(json.dumps({"benchmark": "refine_study", "cpu": cpu_info(), "threads": args.threads,
                      "iters": args.iters, "lr": args.lr, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
