"""The feature loss a fit can afford in a time budget, by a short measurement on this machine.

The paper's loss adds VGG-19 features of every fitted view to the pixel loss. Where the CPU
runs VGG-19 in bfloat16 (AMX, AVX512-BF16) that costs little; where it runs it in float32
(AVX2-only CPUs) the feature loss of seven views dominates the fit many times over. The
quickstart must finish in a few minutes on any 2-core CPU, so it asks this module which loss
to use: it times a few iterations of the latent fit with the weight-free feature loss and
with the VGG-19 loss of one view, on the capture and model of the run, in the precision that
``mgan-fit --precision auto`` takes here, and predicts the whole fit for each choice:

    T(K) = overhead + (iterations + select_iterations) * (t_free + K * t_view)
           + refine * t_refine

where ``t_free`` is a latent iteration with the weight-free loss, ``t_view`` the extra cost of
one view's VGG features (``t_vgg1 - t_free``), K the views per iteration (all fitted views for
the exact loss) and ``t_refine`` a per-pixel refinement iteration. The two starts are both
evaluated during the ``select_iterations`` warm-up, hence their count twice. The richest
choice whose prediction fits the budget wins, in this order: the exact loss, 2 views per
iteration, 1 view, then the weight-free loss (which always runs). The exact loss of a full
``mgan-fit`` run stays the default; this is for runs that must fit a time budget.

    python -m mgan_training.loss_budget CAPTURE --views 0-6 --budget 240

prints the reason on stderr and the choice on stdout: ``vgg 0`` (exact), ``vgg K`` or ``none``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from mgan_runtime.capture import load_capture
from mgan_runtime.cliutil import ArgParser, parse_cli, parse_index_list, run_cli
from mgan_runtime.sysinfo import cpu_info, free_cores

from .checkpoint import load_generator
from .fit import (
    LATENT_ITERATIONS,
    REFINE_ITERATIONS,
    FitConfig,
    Views,
    choose_precision,
    fit_latent,
    fit_pixels,
    initial_latents,
    precision_probe,
    refine_config,
    resolve_device,
)
from .fit.inputs import resolve_model_path
from .vgg import PyramidFeatures, find_vgg_weights, load_feature_extractor

log = logging.getLogger(__name__)

PROG = "python -m mgan_training.loss_budget"
OVERHEAD_SECONDS = 20.0   # start-up, model load, two-start bookkeeping, evaluation and outputs
                          # of the bundled example's fit, 2 cores (measured beside the sum of
                          # its iterations; see docs/benchmarks.md)
CHOICES = (0, 2, 1)       # feature views per iteration, richest first (0: every fitted view)


@dataclass(frozen=True)
class LossChoice:
    """What :func:`choose_feature_loss` chose and why (all times in seconds)."""

    feature_views: int | None   # None: the weight-free loss; 0: VGG-19 on every view; K: K views
    reason: str                 # one sentence for the user
    predicted: dict             # {"exact", "2", "1", "none"}: predicted fit seconds
    t_free: float               # latent iteration, weight-free loss
    t_view: float               # extra per view of VGG-19 features
    t_refine: float             # refinement iteration
    precision: str              # what mgan-fit --precision auto takes here
    vgg: str                    # the VGG-19 file found ("" if none)
    cpu: str                    # CPU model and ISA


def _seconds_per_iteration(run, warmup: int, timed: int) -> float:
    """Seconds per iteration of ``run(iterations, callback)`` after ``warmup`` iterations."""
    stamps: list[float] = []

    def tick(it, info):
        stamps.append(time.perf_counter())
        return False

    run(warmup + timed, tick)
    return (stamps[-1] - stamps[warmup - 1]) / timed


def measure(G, views: Views, extractor, precision: str, *, free_precision: str | None = None,
            timed: int = 3, warmup: int = 2, seed: int = 0) -> dict:
    """``{"t_free", "t_vgg1", "t_refine"}``: seconds per iteration of the latent fit with the
    weight-free loss (in ``free_precision``, default ``precision``) and with ``extractor`` on
    one view per iteration (in ``precision``), and of the refinement."""
    start = initial_latents(G, None, names=["mean"], seed=seed)

    def latent(extr, feature_views, prec):
        def run(n, cb):
            cfg = FitConfig(iterations=n, init="mean", precision=prec, seed=seed,
                            feature_views=feature_views)
            fit_latent(G, views, cfg, extr, start, callback=cb)
        return _seconds_per_iteration(run, warmup, timed)

    t_free = latent(PyramidFeatures(), 0, free_precision or precision)
    t_vgg1 = latent(extractor, 1, precision) if extractor is not None else t_free
    maps = np.zeros((9, views.resolution, views.resolution), np.float32)

    def refine(n, cb):
        fit_pixels(views, refine_config(n, FitConfig().clamps, seed=seed), None, maps, callback=cb)

    return {"t_free": t_free, "t_vgg1": t_vgg1, "t_refine": _seconds_per_iteration(refine, warmup, timed)}


def predict(times: dict, num_views: int, iterations: int, select_iterations: int,
            refine: int, overhead: float = OVERHEAD_SECONDS) -> dict:
    """Predicted fit seconds of each choice (the module docstring's formula)."""
    t_view = max(times["t_vgg1"] - times["t_free"], 0.0)
    steps = iterations + min(select_iterations, iterations)

    def total(k):
        return overhead + steps * (times["t_free"] + k * t_view) + refine * times["t_refine"]

    return {"exact": total(num_views), "2": total(min(2, num_views)), "1": total(1),
            "none": total(0)}


def decide(predicted: dict, budget: float, has_vgg: bool) -> tuple[int | None, str]:
    """``(feature_views or None, reason)``: the richest choice predicted within ``budget``."""
    if not has_vgg:
        return None, "no VGG-19 file found: the weight-free feature loss"
    names = {0: "exact", 2: "2", 1: "1"}
    for k in CHOICES:
        t = predicted[names[k]]
        if t <= budget:
            what = "VGG-19 features of every view" if k == 0 else \
                f"VGG-19 features of {k} view{'s' if k > 1 else ''} per iteration"
            return k, f"{what}: predicted {t:.0f} s, within the {budget:.0f} s budget"
    return None, (f"the weight-free feature loss: predicted {predicted['none']:.0f} s; VGG-19 "
                  f"would take {predicted['1']:.0f} s with one view per iteration and "
                  f"{predicted['exact']:.0f} s with every view, over the {budget:.0f} s budget")


def choose_feature_loss(capture, model, views: Sequence[int], *,
                        iterations: int = LATENT_ITERATIONS,
                        select_iterations: int = 80, refine: int = REFINE_ITERATIONS,
                        budget: float = 240.0, vgg=None, seed: int = 0) -> LossChoice:
    """Choose the feature loss of a fit of ``capture`` through ``model`` within ``budget``.

    Args:
        capture: a capture folder (loaded at the model's resolution).
        model: a checkpoint path (None: the default model).
        views: the fitted view indices.
        iterations, select_iterations, refine: the fit's ``--iters``, ``--select-iters`` and
            ``--refine``.
        budget: seconds the fit may take (start-up to outputs).
        vgg: a VGG-19 file (None: ``MGAN_VGG`` or torch hub's cache, as mgan-fit finds it).
        seed: the fit's seed.

    Returns:
        A :class:`LossChoice`.
    """
    t0 = time.perf_counter()
    found = find_vgg_weights(vgg)
    device = resolve_device("auto")             # where mgan-fit --device auto fits
    G = load_generator(resolve_model_path(model), device)
    cap = load_capture(capture, G.config.resolution).select(list(views))
    fit_views = Views.from_capture(cap, device)
    extractor = load_feature_extractor(found).to(device) if found else None
    # each loss in the precision that mgan-fit --precision auto would take for it
    free_precision, _ = choose_precision("auto", device, G.config.resolution,
                                         precision_probe(G, PyramidFeatures(), device))
    precision = free_precision if extractor is None else choose_precision(
        "auto", device, G.config.resolution, precision_probe(G, extractor, device))[0]
    times = measure(G, fit_views, extractor, precision, free_precision=free_precision, seed=seed)
    predicted = predict(times, len(views), iterations, select_iterations, refine)
    spent = time.perf_counter() - t0
    k, reason = decide(predicted, budget - spent, found is not None)
    info = cpu_info()
    isa = " ".join(info["isa"]) or "no AVX"
    caps = "".join(f", {name}={value}" for name, value in info.get("isa_caps", {}).items())
    return LossChoice(feature_views=k, reason=reason, predicted=predicted,
                      t_free=times["t_free"], t_view=max(times["t_vgg1"] - times["t_free"], 0.0),
                      t_refine=times["t_refine"], precision=precision,
                      vgg=str(found or ""), cpu=f"{info['model']} ({isa}{caps})")


def build_parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=PROG, description="Which feature loss a fit can afford in a time budget "
                  "(measured here); prints 'vgg K' (K views per iteration, 0: every view) or "
                  "'none' (the weight-free loss) on stdout and the reason on stderr.")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--model", default=None, help="checkpoint (default: the default model)")
    p.add_argument("--views", required=True, help="fitted views, e.g. 0-6")
    p.add_argument("--iters", type=int, default=LATENT_ITERATIONS,
                   help=f"the fit's --iters (default {LATENT_ITERATIONS}, mgan-fit's)")
    p.add_argument("--select-iters", type=int, default=80, help="the fit's --select-iters")
    p.add_argument("--refine", type=int, default=REFINE_ITERATIONS, help="the fit's --refine")
    p.add_argument("--budget", type=float, default=240.0, help="seconds the fit may take")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (default: free cores)")
    p.add_argument("--json", action="store_true", help="print the whole record as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_cli(build_parser(), list(sys.argv[1:] if argv is None else argv))
    if isinstance(args, int):
        return args

    def body():
        torch.set_num_threads(args.threads or free_cores())
        choice = choose_feature_loss(args.capture, args.model,
                                     parse_index_list(args.views, "--views"),
                                     iterations=args.iters, select_iterations=args.select_iters,
                                     refine=args.refine, budget=args.budget)
        print(f"loss choice: {choice.reason} ({choice.cpu}, {choice.precision})", file=sys.stderr)
        if args.json:
            print(json.dumps(asdict(choice)))
        else:
            print("none" if choice.feature_views is None else f"vgg {choice.feature_views}")
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
