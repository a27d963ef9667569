"""The whole fit of one capture, as ``mgan-fit`` runs it: :func:`fit_capture`, its options and
its record.

The stages, in order: the embedding of given start maps (``init_maps``: W, W+, W+N), the latent
fit from the starts (or, with ``prior="none"``, the per-pixel fit), the post-refinement (its
weights chosen by a held-back fitted view), the higher resolutions (``out_res``), and the
evaluation of the final maps (and of the latent's own) at the fitted and held-out views. The
function writes nothing: ``mgan-fit`` (:mod:`mgan_training.fit_cli`) writes the record.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mgan_runtime.capture import Capture, load_capture
from mgan_runtime.errors import MganError
from mgan_runtime.mapio import load_maps
from mgan_runtime.maps import PAPER_CLAMPS, Clamps, clamp
from mgan_runtime.seams import (
    TILEABLE_SCORE,
    close_seams,
    make_tileable,
    max_seam_score,
    max_zone_score,
    seam_scores,
    tile_score,
)

from ..checkpoint import generator_from_checkpoint, load_checkpoint
from ..device import PRECISIONS, choose_precision, log_precision, resolve_device
from ..latents import LatentCode
from ..networks import set_wrap
from ..vgg import DEFAULT_FEATURE_WEIGHTS, load_feature_extractor
from .config import (
    INITS,
    LATENT_ITERATIONS,
    PIXEL_ITERATIONS,
    REFINE_COVERAGE_GROUPS,
    REFINE_COVERAGE_SIGMA,
    REFINE_COVERAGE_WEIGHT,
    REFINE_ITERATIONS,
    REFINE_PRIOR_MAPS,
    REFINE_PRIOR_WEIGHT,
    REFINE_SEAM_CANDIDATES,
    REFINE_SEAM_WEIGHT,
    EmbedConfig,
    FitConfig,
    FitState,
    PixelFitConfig,
    Views,
    map_factors,
    refine_config,
)
from .embed import embed_maps
from .engine import aborted
from .inputs import capture_name, resolve_model_path, select_views
from .latent_fit import fit_latent, initial_latents, precision_probe
from .loss import image_loss, upsample_maps
from .outputs import evaluate
from .pixels import choose_refinement, fit_pixels

log = logging.getLogger(__name__)

PRIORS = ("gan", "none")

StageCallback = Callable[[str, int, dict], Any]


@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`fit_capture`: the options of ``mgan-fit``, with its defaults."""

    views: tuple[int, ...] | None = None   # indices of the fitted views (None: all not held out)
    holdout: tuple[int, ...] = ()          # indices of the views only evaluated
    resolution: int | None = None          # working resolution of a capture given as a path
                                           # (None: the model's; 256 with prior "none")
    prior: str = "gan"                     # "gan": fit the latent; "none": the maps per pixel
    iterations: int | None = None          # latent (or per-pixel) fit, the warm-up included
                                           # (None: LATENT_ITERATIONS, or PIXEL_ITERATIONS
                                           # with prior "none")
    strategy: int = 3                      # 1: W+ only; 2: W+ and noise jointly; 3: alternate
    optimizer: str = "adam"                # "adam" (persistent) or "sign" (the authors' step)
    lr: float | None = None                # learning rate (None: 0.02; 0.01 per pixel)
    init: str = "auto"                     # "auto" (both starts, keep the better), "mean" or
                                           # "low_roughness"
    select_iterations: int = 80            # warm-up iterations of the two starts
    embed_iterations: int = 300            # per latent space, embedding ``init_maps``
    refine: int | None = None              # post-refinement iterations (None: REFINE_ITERATIONS
                                           # after a latent fit, 0 after a per-pixel fit)
    refine_prior: float = REFINE_PRIOR_WEIGHT      # refinement: pull toward the latent's maps
    refine_prior_maps: tuple[float, float, float, float] = REFINE_PRIOR_MAPS
                                           # that pull's factor per map (albedo, normal,
                                           # roughness, specular; 0 frees a map)
    refine_coverage: float = REFINE_COVERAGE_WEIGHT  # refinement: highlight-coverage prior
    refine_select: bool = True             # refinement: choose those weights or none by the
                                           # last fitted view held back (needs 3 fitted views)
    refine_sigma: float = REFINE_COVERAGE_SIGMA    # half-vector angle (radians) of the coverage
    refine_groups: int = REFINE_COVERAGE_GROUPS    # coverage target per K albedo groups (0: one)
    refine_seam: float | None = None       # refinement: weight of the wrap's steps (None:
                                           # 0, and with tileable the best of
                                           # REFINE_SEAM_CANDIDATES)
    coverage: float = 0.0                  # latent fit: weight of the coverage prior (0: off)
    noise_reg: float = 0.0                 # latent fit: weight of the noise inputs'
                                           # regularization (0: off)
    out_res: int | None = None             # then per pixel at twice the size, up to this
    out_res_iters: int = 20                # iterations per doubling toward out_res
    pixel_weight: float = 1.0              # lambda1, weight of the pixel MSE
    feature_weight: float | None = None    # lambda2 (None: the feature source's; 0: none)
    feature_views: int = 0                 # feature loss on K views per iteration (0: all)
    vgg: str | None = None                 # VGG-19 file, "none" (weight-free loss) or None
                                           # ($MGAN_VGG, torch hub's cache, else weight-free)
    vgg_pool: str = "max"                  # VGG pooling: "max" or "avg"
    clamps: Clamps = PAPER_CLAMPS          # value ranges of the maps (roughness clamp)
    device: str = "auto"                   # "auto", "cpu", "cuda[:N]" (a model given as a
                                           # module runs on its own device)
    precision: str = "auto"                # "auto" (bf16 where native and measured faster),
                                           # "fp32" or "bf16"
    channels_last: bool = True             # channels_last generator and feature network
    seed: int = 0                          # seed of everything random
    tileable: bool = False                 # maps that tile: the latent fit through the
                                           # generator with circular padding (set_wrap), the
                                           # final maps' wrap closed (a "tile" stage,
                                           # mgan_runtime.seams.close_seams)

    def __post_init__(self):
        for name in ("views", "holdout"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(int(i) for i in value))
        if self.prior not in PRIORS:
            raise MganError(f"FitOptions.prior must be one of {PRIORS}, found {self.prior!r}")
        if self.init not in INITS:
            raise MganError(f"FitOptions.init must be one of {INITS}, found {self.init!r}")
        if self.precision not in ("auto",) + tuple(PRECISIONS):
            raise MganError(f"FitOptions.precision must be auto, fp32 or bf16, found "
                            f"{self.precision!r}")
        if self.iterations is not None:
            _at_least("iterations", self.iterations, 1)
        for name, low in (("select_iterations", 1), ("embed_iterations", 0),
                          ("out_res_iters", 0), ("refine_groups", 0), ("feature_views", 0)):
            _at_least(name, getattr(self, name), low)
        if self.refine is not None:
            _at_least("refine", self.refine, 0)
        object.__setattr__(self, "refine_prior_maps", map_factors(
            "FitOptions.refine_prior_maps", self.refine_prior_maps))
        if self.refine_seam is not None and not (math.isfinite(self.refine_seam)
                                                 and self.refine_seam >= 0):
            raise MganError(f"FitOptions.refine_seam must be None or a finite number >= 0, found "
                            f"{self.refine_seam}")
        for name in ("refine_prior", "refine_coverage", "refine_sigma", "coverage", "noise_reg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name == "refine_sigma" and v == 0):
                raise MganError(f"FitOptions.{name} must be a finite number "
                                f"{'> 0' if name == 'refine_sigma' else '>= 0'}, found {v}")
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise MganError(f"FitOptions.lr must be > 0, found {self.lr}")

    @property
    def fit_iterations(self) -> int:
        """``iterations``, or its default for the prior."""
        if self.iterations is not None:
            return self.iterations
        return LATENT_ITERATIONS if self.prior == "gan" else PIXEL_ITERATIONS

    @property
    def refine_iterations(self) -> int:
        """``refine``, or its default for the prior."""
        if self.refine is not None:
            return self.refine
        return REFINE_ITERATIONS if self.prior == "gan" else 0

    def fit_config(self, precision: str) -> FitConfig:
        """The :class:`FitConfig` of the latent fit."""
        return FitConfig(iterations=self.fit_iterations, strategy=self.strategy,
                         optimizer=self.optimizer, lr=self.lr if self.lr is not None else 0.02,
                         pixel_weight=self.pixel_weight, feature_weight=self.feature_weight,
                         clamps=self.clamps, init=self.init,
                         select_iterations=self.select_iterations, precision=precision,
                         channels_last=self.channels_last, seed=self.seed,
                         feature_views=self.feature_views, coverage_weight=self.coverage,
                         coverage_sigma=self.refine_sigma, noise_weight=self.noise_reg)

    def pixel_config(self, precision: str) -> PixelFitConfig:
        """The :class:`PixelFitConfig` of the per-pixel fit (``prior="none"``)."""
        return PixelFitConfig(iterations=self.fit_iterations,
                              lr=self.lr if self.lr is not None else 0.01,
                              pixel_weight=self.pixel_weight, feature_weight=self.feature_weight,
                              clamps=self.clamps, precision=precision,
                              channels_last=self.channels_last, seed=self.seed)


def _at_least(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise MganError(f"FitOptions.{name} must be an integer >= {low}, found {value!r}")


@dataclass
class FitReport:
    """What :func:`fit_capture` returns: the record of one capture's fit (what ``mgan-fit``
    writes to ``report.json``, the maps, the renders and the latent)."""

    status: str                            # "done", "stopped" (callback or abort) or "nan"
    message: str                           # what happened, one line
    prior: str                             # "gan" or "none"
    stages: list[dict]                     # per stage: "stage" ("latent" or "per-pixel",
                                           # "refine", "refine-<R>"), resolution, iterations,
                                           # seconds, status, its weights
    best: dict                             # first stage's best: {"iteration", "pixel_mse"}
    metrics: dict                          # RMSE and SSIM of the final maps' renders per view:
                                           # {"fitted": ..., "holdout": ...} (view_metrics)
    history: dict                          # first stage per iteration: "loss", "pixel",
                                           # "feature" (and "phase" for a latent fit)
    maps: np.ndarray                       # [9, R, R] the final maps
    capture: Capture                       # the photos at the final maps' resolution
    renders: np.ndarray                    # [N, 3, R, R] the final maps at every view
    fitted: list[int]                      # indices of the fitted views
    holdout: list[int]                     # indices of the held-out views
    fit_config: dict                       # FitConfig (or PixelFitConfig) of the first stage
    features: dict                         # feature loss: {"kind", "source", "weight"}
    precision: str                         # "fp32" or "bf16", as run
    precision_reason: str                  # why that precision
    iterations: int                        # iterations of the first stage
    seconds: float                         # wall time of fit_capture
    seconds_per_iteration: float           # of the first stage
    start: dict | None = None              # latent fit: {"chosen": start, and the warm-up's
                                           # "iterations", "window", "smoothed_pixel_mse", ...}
    init_maps: dict | None = None          # with init_maps: {"iterations", "spaces": {space:
                                           # {"map_rmse", "loss"}}}
    resumed_from: int | None = None        # the iteration a resumed latent fit continued from
    metrics_latent: dict | None = None     # metrics of the latent's own maps (when refined)
    latent_maps: np.ndarray | None = None  # [9, r, r] the latent's clamped decode
    latent: LatentCode | None = None       # the best latent (prior "gan")
    state: FitState | None = None          # the latent fit's state: ``resume=`` continues it
    seams: dict | None = None              # the seam measure of the final maps
                                           # (mgan_runtime.seams.seam_scores)
    seams_latent: dict | None = None       # the same of the latent's own maps (when refined)

    @property
    def resolution(self) -> int:
        """Side of the final maps in pixels."""
        return int(self.maps.shape[-1])

    @property
    def view_names(self) -> dict:
        """``{"fitted": [view names], "holdout": [view names]}``."""
        names = self.capture.names
        return {"fitted": [names[i] for i in self.fitted],
                "holdout": [names[i] for i in self.holdout]}


def load_fit_model(model: str | os.PathLike | None, device: torch.device | str = "cpu"):
    """The generator of a checkpoint, frozen and in eval mode on ``device``.

    Args:
        model: a checkpoint file or a folder (:func:`resolve_model_path`; None: the default
            model, ``models/default/``).
        device: where the generator goes.

    Returns:
        ``(G, stored latents, checkpoint file)``; the stored latents are the checkpoint's
        ``latents`` (``{name: {"w_plus", "noise"}}``, possibly empty).
    """
    path = resolve_model_path(None if model is None else str(model))
    ckpt = load_checkpoint(path)
    G = generator_from_checkpoint(ckpt, source=str(path)).to(device).eval().requires_grad_(False)
    return G, ckpt.get("latents") or {}, path


def start_names(init: str, init_maps: bool = False) -> list[str]:
    """The starts a fit needs: both for ``init="auto"``, else the one named; only the mean
    (the start of the embedding) when it starts from given maps."""
    if init_maps or init == "mean":
        return ["mean"]
    return ["low_roughness"] if init == "low_roughness" else ["mean", "low_roughness"]


def feature_weight_of(feature_weight: float | None, extractor: nn.Module | None) -> float:
    """lambda2 as used: ``feature_weight``, or the default of the extractor's kind."""
    if feature_weight is not None:
        return feature_weight
    return DEFAULT_FEATURE_WEIGHTS.get(getattr(extractor, "kind", ""), 0.0)


@dataclass
class _Run:
    """What the stages of one fit share."""

    options: FitOptions
    capture: Capture                       # at the working resolution
    source: str                            # where to read it at other resolutions
    label: str                             # the capture's name, in log lines
    fitted: list[int]
    holdout: list[int]
    device: torch.device
    views: Views                           # the fitted views on the device
    G: nn.Module | None
    extractor: nn.Module | None
    precision: str
    precision_reason: str
    starts: Mapping[str, LatentCode] | None
    abort: Any                             # the caller's abort flag (or None)
    callback: StageCallback | None
    stopped: list = field(default_factory=list)    # [True] once the callback asked to stop

    def aborted(self) -> bool:
        """Should the stages stop: the abort flag is set, or the callback asked to stop."""
        return bool(self.stopped) or aborted(self.abort)

    def stage_callback(self, stage: str, total: int, counted: bool = False,
                       extra: dict | None = None):
        """The inner callback of a stage: ``callback(stage, iteration, info)`` with
        ``info["total"]`` (and ``extra``); ``counted``: iterations counted here (each latent
        space of the embedding counts from 0)."""
        count = [0]

        def inner(it, info):
            if self.callback is None:
                return False
            if counted:
                it, count[0] = count[0], count[0] + 1
            if self.callback(stage, it, dict(info, total=total, **(extra or {}))):
                self.stopped.append(True)
                return True
            return False
        return inner


def fit_capture(
    capture: Capture | str | os.PathLike,
    model: nn.Module | str | os.PathLike | None,
    options: FitOptions = FitOptions(),
    *,
    callback: StageCallback | None = None,
    abort=None,
    resume: FitState | None = None,
    init_maps: np.ndarray | str | os.PathLike | None = None,
    starts: Mapping[str, LatentCode] | None = None,
    extractor: nn.Module | None = None,
) -> FitReport:
    """Fit SVBRDF maps to one capture's photos and evaluate them (module docstring).

    Args:
        capture: a :class:`mgan_runtime.capture.Capture` at the working resolution (the
            model's), or its folder or JSON file (read with ``load_capture`` at
            ``options.resolution``). ``options.out_res`` reads the photos again at the higher
            resolutions from that path (a ``Capture``'s ``source``).
        model: the generator (a module: the fit runs on its device, frozen), or a checkpoint
            file or folder (:func:`load_fit_model`; its stored starts are used), or None: the
            default model (``models/default/``, as ``mgan-fit`` without ``--model``). Not used
            with ``options.prior == "none"``.
        options: :class:`FitOptions`.
        callback: ``callback(stage, iteration, info)`` after every iteration of every stage:
            ``stage`` is "embed", "latent", "per-pixel", "refine" or "refine-<R>" (the names in
            :attr:`FitReport.stages`), ``iteration`` counts from 0 within the stage (a resumed
            latent fit from its saved iteration), ``info`` is the stage's own (see
            :func:`fit_latent`: "loss", "pixel", "best_loss", "snapshot", ...; :func:`fit_pixels`)
            with ``info["total"]``, the iterations of the stage. With ``tileable`` and no
            ``refine_seam`` the refinement stages run once per candidate weight, each call
            with ``info["seam_weight"]``. A true return value stops the run: status
            "stopped", with the best result so far.
        abort: a ``threading.Event`` (or a callable) checked before every iteration; set, it
            stops the run as the callback does.
        resume: the :class:`FitState` of an earlier latent fit of this capture, to continue
            (:attr:`FitReport.state`, or ``mgan_training.fit.state.load_state``).
        init_maps: maps ``[9, R, R]`` at the working resolution (or a path, read with
            ``load_maps``) to start from: embedded first (latent fit), or the per-pixel start.
            Not used when resuming.
        starts: ``{name: LatentCode}``, the starts of the latent fit (default
            :func:`initial_latents` of the model for :func:`start_names`).
        extractor: the feature network (default: ``options.vgg`` loaded with
            :func:`mgan_training.vgg.load_feature_extractor`; none with ``feature_weight=0``).

    Returns:
        :class:`FitReport` (with status "nan", the best result before the loss became NaN).

    Raises:
        MganError: bad capture, model, views, maps or options, before any fitting.
    """
    t0 = time.perf_counter()
    opts = options
    run = _prepare(capture, model, opts, init_maps is not None, resume, starts, extractor)
    run.abort, run.callback = abort, callback
    init = init_maps if init_maps is None or isinstance(init_maps, np.ndarray) else \
        load_maps(init_maps, run.capture.resolution)
    torch.manual_seed(opts.seed)
    if opts.prior == "gan":
        rec = _latent_stage(run, resume, init)
    else:
        rec = _pixel_stage(run, init)
    final = run.capture
    refines = any(it > 0 for _, it, _ in refine_plan(opts, run.views.resolution))
    if rec["status"] == "done" and opts.tileable and opts.refine_seam is None and refines:
        rec["maps"], final = _tileable_refinement(run, rec)
    elif rec["status"] == "done":
        rec["maps"], final = _refine_stages(run, rec)
        if opts.tileable and rec["status"] == "done":
            rec["maps"] = _tile_stage(rec, opts.clamps)
    renders, metrics = evaluate(rec["maps"], final, run.fitted, run.holdout, opts.clamps)
    if rec.get("latent_maps") is not None and len(rec["stages"]) > 1:
        _, rec["metrics_latent"] = evaluate(rec["latent_maps"], run.capture, run.fitted,
                                            run.holdout, opts.clamps)
        rec["seams_latent"] = seam_scores(clamp(rec["latent_maps"], opts.clamps))
    rec["seams"] = seam_scores(clamp(rec["maps"], opts.clamps))
    if run.stopped and rec["status"] == "stopped":
        rec["message"] = "stopped by the callback"
    stages = rec["stages"]
    return FitReport(
        **rec, prior=opts.prior, metrics=metrics, capture=final, renders=renders,
        fitted=run.fitted, holdout=run.holdout,
        features={"kind": getattr(run.extractor, "kind", "none"),
                  "source": getattr(run.extractor, "source", "pixel loss only"),
                  "weight": feature_weight_of(opts.feature_weight, run.extractor)},
        precision=run.precision, precision_reason=run.precision_reason,
        iterations=sum(s.get("iterations", 0) for s in stages[:1]),
        seconds=time.perf_counter() - t0,
        seconds_per_iteration=stages[0]["seconds_per_iteration"])


def _prepare(capture, model, opts: FitOptions, with_init_maps: bool, resume, starts,
             extractor) -> _Run:
    """Everything checked and loaded before the first iteration."""
    G, stored = None, None
    if opts.prior == "gan":
        if isinstance(model, nn.Module):
            G, device = model, next(model.parameters()).device
        else:
            device = resolve_device(opts.device)
            G, stored, _ = load_fit_model(model, device)
    else:
        device = resolve_device(opts.device)
    if G is not None and opts.tileable:
        G = set_wrap(copy.deepcopy(G))      # circular padding on a copy: the latent's maps tile
    model_res = G.config.resolution if G is not None else None
    if opts.resolution is not None and model_res is not None and opts.resolution != model_res:
        raise MganError(f"resolution {opts.resolution}: the model makes {model_res}x{model_res} "
                        f"maps (use out_res for more)")
    if isinstance(capture, Capture):
        cap, source = capture, capture.source
    else:
        cap, source = load_capture(capture, opts.resolution or model_res or 256), str(capture)
    where = source or "capture"
    if model_res is not None and cap.resolution != model_res:
        raise MganError(f"{where}: the photos are {cap.resolution} px but the model makes "
                        f"{model_res}x{model_res} maps (load the capture at {model_res})")
    fitted, holdout = select_views(cap.num_views, opts.views, opts.holdout, where,
                                   labels=("views", "holdout"))
    if opts.feature_weight == 0:
        extractor = None
    elif extractor is None:
        extractor = load_feature_extractor(opts.vgg, pool=opts.vgg_pool)
    precision, reason = _precision(opts, G, extractor, device, cap.resolution)
    if G is not None and starts is None and resume is None:
        starts = initial_latents(G, stored, names=start_names(opts.init, with_init_maps),
                                 seed=opts.seed)
    return _Run(options=opts, capture=cap, source=source,
                label=capture_name(Path(source)) if source else "capture", fitted=fitted,
                holdout=holdout, device=device,
                views=Views.from_capture(cap.select(fitted), device), G=G, extractor=extractor,
                precision=precision, precision_reason=reason, starts=starts, abort=None,
                callback=None)


def _precision(opts: FitOptions, G, extractor, device, resolution: int) -> tuple[str, str]:
    """``(precision, reason)``: as requested, or "auto" measured here (bf16 only where native
    and faster on this model and loss)."""
    if opts.precision != "auto":
        return choose_precision(opts.precision, device, resolution)
    probe = precision_probe(G, extractor, device, channels_last=opts.channels_last) \
        if G is not None else None
    precision, reason = choose_precision("auto", device, resolution, probe)
    log_precision("auto", precision, reason)
    return precision, reason


def _latent_stage(run: _Run, resume: FitState | None, init: np.ndarray | None) -> dict:
    """The embedding of the start maps (if any) and the latent fit: FitReport fields."""
    opts, G = run.options, run.G
    cfg = opts.fit_config(run.precision)
    starts = run.starts
    rec: dict = {}
    if init is not None and resume is None:    # a resumed fit continues its own latent
        ecfg = EmbedConfig(iterations=opts.embed_iterations, clamps=opts.clamps,
                           precision=run.precision, seed=opts.seed)
        res = embed_maps(G, init, ecfg, start=starts["mean"] if starts else None,
                         callback=run.stage_callback("embed", ecfg.iterations * len(ecfg.spaces),
                                                     counted=True), abort=run.aborted)
        rec["init_maps"] = {"iterations": opts.embed_iterations,
                            "spaces": {r.space: {"map_rmse": r.map_rmse, "loss": r.loss}
                                       for r in res}}
        starts = {"init_maps": LatentCode(res[-1].latent.w_plus, res[-1].latent.noise,
                                          "init_maps")}
    result = fit_latent(G, run.views, cfg, run.extractor, None if resume else starts,
                        callback=run.stage_callback("latent", cfg.iterations), abort=run.aborted,
                        resume=resume)
    rec.update(status=result.status, message=result.message, maps=result.maps,
               latent_maps=result.maps, history=result.history, latent=result.latent,
               state=result.state, fit_config=cfg.to_dict(),
               start={"chosen": result.start, **result.selection},
               best={"iteration": result.best_iteration, "pixel_mse": result.best_loss},
               stages=[{"stage": "latent", "resolution": run.views.resolution,
                        "iterations": result.iterations, "seconds": result.seconds,
                        "seconds_per_iteration": result.seconds_per_iteration,
                        "coverage_weight": cfg.coverage_weight, "status": result.status}])
    if resume is not None:
        rec["resumed_from"] = resume.iteration
    return rec


def _pixel_stage(run: _Run, init: np.ndarray | None) -> dict:
    """The per-pixel fit (``prior="none"``): FitReport fields."""
    cfg = run.options.pixel_config(run.precision)
    result = fit_pixels(run.views, cfg, run.extractor, init, abort=run.aborted,
                        callback=run.stage_callback("per-pixel", cfg.iterations))
    return dict(status=result.status, message=result.message, maps=result.maps,
                history=result.history, fit_config=_config_dict(cfg),
                best={"iteration": result.best_iteration, "pixel_mse": result.best_loss},
                stages=[{"stage": "per-pixel", "resolution": run.views.resolution,
                         "iterations": result.iterations, "seconds": result.seconds,
                         "seconds_per_iteration": result.seconds_per_iteration,
                         "status": result.status}])


def _config_dict(cfg) -> dict:
    d = dataclasses.asdict(cfg)
    d["clamps"] = cfg.clamps.to_dict()
    return d


def refine_plan(options: FitOptions, resolution: int) -> list[tuple[int, int, str]]:
    """The stages after the fit: ``(resolution, iterations, name)`` of the post-refinement
    ("refine") and of each doubling toward ``out_res`` ("refine-<R>")."""
    plan = []
    if options.refine_iterations > 0:
        plan.append((resolution, options.refine_iterations, "refine"))
    if options.out_res:
        r = resolution
        while r < options.out_res:
            r *= 2
            plan.append((min(r, options.out_res), options.out_res_iters,
                         f"refine-{min(r, options.out_res)}"))
    return plan


def _refine_stages(run: _Run, rec: dict, seam: float | None = None) -> tuple[np.ndarray, Capture]:
    """Post-refinement and higher resolutions (pixel loss only, as the newer official code),
    their stages added to ``rec``: ``(final maps, the capture at their resolution)``; ``seam``
    overrides the options' weight of the wrap's steps."""
    opts = run.options
    maps, final = rec["maps"], run.capture
    for res, iters, name in refine_plan(opts, run.views.resolution):
        if iters <= 0 and res == maps.shape[-1]:
            continue
        cap_r = run.capture if res == run.capture.resolution else _capture_at(run, res)
        v_r = Views.from_capture(cap_r.select(run.fitted), run.device)
        start = upsample_maps(maps, res)
        r_cfg, selection = _refine_config(run, name, iters, v_r, start, seam)
        extra = None if seam is None else {"seam_weight": seam}
        rr = fit_pixels(v_r, r_cfg, None, start, abort=run.aborted, stage=name,
                        callback=run.stage_callback(name, iters, extra=extra))
        maps, final = rr.maps, cap_r
        rec["stages"].append({"stage": name, "resolution": res, "iterations": rr.iterations,
                              "seconds": rr.seconds,
                              "pixel_mse_before": image_loss(start, v_r, opts.clamps),
                              "pixel_mse_after": rr.best_loss, "status": rr.status,
                              "prior_weight": r_cfg.prior_weight,
                              "prior_map_weights": list(r_cfg.prior_map_weights),
                              "coverage_weight": r_cfg.coverage_weight,
                              "coverage_sigma": r_cfg.coverage_sigma,
                              "coverage_groups": r_cfg.coverage_groups,
                              "seam_weight": r_cfg.seam_weight,
                              **({"selection": selection} if selection else {})})
        if rr.status != "done":
            rec["status"], rec["message"] = rr.status, rr.message
            break
    return maps, final


def _tileable_refinement(run: _Run, rec: dict) -> tuple[np.ndarray, Capture]:
    """``--tileable`` without ``--refine-seam``: the refinement and the tile stage once per
    weight of :data:`REFINE_SEAM_CANDIDATES`; the result whose maps tile (seam and zone scores
    at most the limit) and render the fitted views best, else the one that comes closest to
    tiling. Its stages go into ``rec``, the tile stage saying what each weight gave (and the
    callback's ``info["seam_weight"]`` which refinement it reports). A weight whose refinement
    became NaN is left out; a stop keeps the best finished candidate (status "stopped"), or
    ends as a plain fit would where none finished."""
    opts, tried, notes = run.options, [], {}
    for weight in REFINE_SEAM_CANDIDATES:
        cand = {**rec, "stages": list(rec["stages"])}
        t0 = time.perf_counter()
        maps, final = _refine_stages(run, cand, seam=weight)
        if cand["status"] == "nan" and (tried or weight != REFINE_SEAM_CANDIDATES[-1]):
            notes[f"{weight:g}"] = {"status": "nan", "message": cand.get("message")}
            continue
        if cand["status"] != "done":
            if not tried:                        # nothing finished: as a plain fit ends
                rec.update(stages=cand["stages"], status=cand["status"],
                           message=cand.get("message"))
                return maps, final
            rec.update(status=cand["status"], message=cand.get("message"))
            break
        cand["maps"] = maps
        tiled = _tile_stage(cand, opts.clamps)
        views = Views.from_capture(final.select(run.fitted), run.device)
        tile = cand["stages"][-1]                # the scores of ``tiled``, as recorded
        worst = max(tile["seam_max_after"] or 0.0, tile["zone_max_after"] or 0.0)
        tried.append((weight, cand, tiled, final, image_loss(tiled, views, opts.clamps), worst,
                      time.perf_counter() - t0))
    tiling = [t for t in tried if t[5] <= TILEABLE_SCORE]
    weight, cand, tiled, final = (min(tiling, key=lambda t: t[4]) if tiling else
                                  min(tried, key=lambda t: t[5]))[:4]
    cand["stages"][-1]["seam_weights"] = {
        **{f"{t[0]:g}": {"fitted_mse": t[4], "seam_and_zone_max": t[5], "seconds": t[6]}
           for t in tried}, **notes}
    cand["stages"][-1]["seam_weight_chosen"] = weight
    rec["stages"] = cand["stages"]
    return tiled, final


def _tile_stage(rec: dict, clamps: Clamps) -> np.ndarray:
    """The final maps (from the generator with circular padding, refined) made to tile with
    the least change (:func:`mgan_runtime.seams.close_seams`; the full blend,
    ``make_tileable``, only where that does not reach the limit and the blend comes closer),
    within the fit's ``clamps``; the stage added to ``rec``."""
    t0 = time.perf_counter()
    before = rec["maps"]
    closed = close_seams(before)
    maps = closed.maps
    method = f"ramp of the wrap's step over {closed.band} lines" if closed.band else \
        "none (the maps tile)"
    worst = max(closed.score_after or 0.0, closed.zone_after or 0.0)
    if closed.band and worst > TILEABLE_SCORE:       # the ramp is not enough: the blend, if
        blended = make_tileable(before)              # it does better
        if tile_score(blended) < worst:
            maps, method = blended, "gradient-domain periodic blend"
    maps = clamp(maps, clamps)
    rec["stages"].append({"stage": "tile", "resolution": int(maps.shape[-1]), "iterations": 0,
                          "seconds": time.perf_counter() - t0, "status": "done",
                          "method": method + " (mgan_runtime.seams)",
                          "seam_max_before": closed.score_before,
                          "seam_max_after": max_seam_score(maps),
                          "zone_max_after": max_zone_score(maps),
                          "change_rmse": float(np.sqrt(np.mean((maps - before) ** 2)))})
    return maps


def _capture_at(run: _Run, resolution: int) -> Capture:
    if not run.source:
        raise MganError(f"fit_capture: out_res {resolution} reads the photos again at that "
                        f"resolution: give the capture's folder (or a Capture with a source)")
    return load_capture(run.source, resolution)


def _refine_config(run: _Run, name: str, iters: int, views: Views, start: np.ndarray,
                   seam: float | None = None) -> tuple[PixelFitConfig, dict | None]:
    """The PixelFitConfig of a stage after the fit, and the refinement's choice (or None)."""
    opts = run.options
    if seam is None:
        seam = (REFINE_SEAM_WEIGHT if opts.tileable else 0.0) if opts.refine_seam is None \
            else opts.refine_seam
    if name != "refine":   # the higher resolutions: the pixel loss alone (and the wrap's term)
        return PixelFitConfig(iterations=iters, lr=0.01, feature_weight=0.0, clamps=opts.clamps,
                              seam_weight=seam, seed=opts.seed), None
    cfg = refine_config(iters, opts.clamps, prior_weight=opts.refine_prior,
                        coverage_weight=opts.refine_coverage, coverage_sigma=opts.refine_sigma,
                        coverage_groups=opts.refine_groups, seam_weight=seam,
                        prior_map_weights=opts.refine_prior_maps, seed=opts.seed)
    if not (opts.refine_select and len(views) >= 3 and (cfg.prior_weight or cfg.coverage_weight)):
        return cfg, None
    log.info("%s: choosing the refinement (regularized or plain, the last fitted view held "
             "back)", run.label)
    cfg, selection = choose_refinement(views, start, cfg, abort=run.aborted)
    log.info("%s: refinement chosen by the held-back view %s: %s (RMSE %s)", run.label,
             selection["holdback"], selection["chosen"],
             ", ".join(f"{k} {v:.4f}" for k, v in selection["rmse"].items()))
    return cfg, selection
