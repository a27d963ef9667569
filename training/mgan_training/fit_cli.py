"""``mgan-fit``: capture folders -> latent.npz, maps, re-renderings, held-out error, report.

    mgan-fit CAPTURE [CAPTURE ...] --out OUT [--model CKPT] [--views 0-6 --holdout 7,8]
    mgan-fit PARENT_FOLDER --out OUT                 # every capture folder inside, in turn
    torchrun --nproc-per-node 4 -m mgan_training.fit_cli PARENT --out OUT  # spread over ranks
    mgan-fit --embed MAPS --out OUT                  # map RMSE of the W, W+, W+N embeddings

Each capture gets ``OUT/<capture>/``:

* ``latent.npz`` (the DESIGN.md contract; the best latent, written every ``--save-every``
  iterations, on Ctrl-C and at the end) and ``fit_state.npz`` (optimizer state, for
  ``--resume``);
* ``maps/`` (8-bit, with ``tex.png``) and ``maps/16bit/`` (``save_maps``): the final maps
  (after the ``--refine`` stage, on by default after a latent fit, and ``--out-res``;
  ``maps_latent/`` then holds the latent's own decode, 16-bit);
* ``renders/<view>.png`` and ``renders/<view>_vs_photo.png`` (photo | render) for fitted and
  held-out views;
* ``report.json``: settings, model and feature-loss source, per-view RMSE and SSIM of the fitted
  and held-out views, loss per iteration, wall time, seconds per iteration;
* ``summary.png``: the maps (named) and the loss curve (axes, ticks), then rows "photos" and
  "renders" of every view, named, held-out renders tagged "held out" and framed in red;
* ``index.html``: the self-contained viewer (``mgan_runtime.viewer``): live relighting of the
  maps in the browser, maps, photos beside re-renders with per-view RMSE/SSIM, loss, settings.

Views: ``--views`` (default: all views not held out) are fitted, ``--holdout`` views are only
evaluated. Any number of views from 1 to 25 works; a held-out evaluation needs at least one
held-out view, and a holdout that leaves no view to fit, overlapping lists or indices out of
range are errors. A capture with one image is fitted with that image (there is nothing left to
hold out, so ``--holdout`` is refused for it).

Output safety (``mgan_runtime.outputs``): ``OUT/<capture>/`` must be new, or an earlier mgan-fit
result with ``--resume`` / ``--force`` (never a capture folder, never a folder with files
mgan-fit did not write when replacing it); it holds ``.incomplete`` until every output is
written, and readers refuse it meanwhile. ``--resume`` refuses a state made with other model
weights, views, resolution or loss settings, naming the difference.

Ranks: under ``torchrun`` (``WORLD_SIZE`` > 1) rank r fits the captures whose index i (in the
sorted list) has ``i % WORLD_SIZE == r``, on ``cuda:LOCAL_RANK`` when CUDA is used; no process
group is needed. Bad input (captures, model, VGG file, options) is checked for every capture
before anything is fitted or written: one line on stderr, exit status 2. A loss that becomes NaN
stops that capture with the best latent written and exits 2 at the end; Ctrl-C stops after the
current iteration, writes everything and exits 130 (``--resume`` continues).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mgan_runtime import maps as M
from mgan_runtime.capture import Capture, load_capture
from mgan_runtime.cliutil import (
    parse_cli,
    progress_bar,
    run_cli,
    setup_logging,
)
from mgan_runtime.errors import CaptureError, MganError
from mgan_runtime.fileio import jsonable, read_json, write_image, write_json
from mgan_runtime.latent import Latent, clamps_extra, save_latent
from mgan_runtime.mapio import load_maps, maps_to_images
from mgan_runtime.outputs import (
    begin_incomplete,
    check_target,
    files_under,
    finish_incomplete,
    state_of,
)
from mgan_runtime.preview import image_grid
from mgan_runtime.sysinfo import retain_freed_memory

from .device import cpu_kernels

# the inputs and the fit-state file live in the fit package; their names stay importable here
from .fit.inputs import (  # noqa: F401
    DEFAULT_MODEL,
    MAX_VIEWS,
    REPO_ROOT,
    TRAINING_STATE,
    capture_name,
    expand_captures,
    is_capture,
    resolve_model_path,
    select_views,
)
from .fit.outputs import evaluate, summary_image, write_maps  # noqa: F401
from .fit.state import STATE_FILE, load_state, save_state, state_provenance  # noqa: F401
from .fit_args import CLAMP_PRESETS, PROG, build_parser, check_args, clamps_of  # noqa: F401

log = logging.getLogger(__name__)

REPORT_FORMAT = "mgan-fit-report"


# ---------------------------------------------------------------------------------------------
# Jobs


@dataclass
class _Job:
    name: str
    path: Path
    capture: Capture             # at the working resolution
    fit_idx: list[int]
    hold_idx: list[int]
    out: Path
    resume: dict | None = None   # loaded fit_state.npz
    skip: str = ""               # reason to skip (resume of a finished fit)
    mode: str = "new"            # what outputs.check_target said: new, replace or resume
    init_maps: np.ndarray | None = None   # --init-maps, read before any work
    provenance: dict | None = None        # what the saved state was made with (--resume)


# ---------------------------------------------------------------------------------------------
# The work


@dataclass
class _Context:
    args: argparse.Namespace
    device: object
    precision: str
    clamps: M.Clamps
    extractor: object
    G: object = None
    ckpt_latents: dict | None = None
    model_path: Path | None = None
    model_sha256: str = ""
    starts: dict | None = None
    abort: threading.Event = field(default_factory=threading.Event)
    quiet: bool = False
    rank: int = 0
    precision_reason: str = ""
    embed_mode: str = "new"
    allocator: str = ""


def _progress(ctx: _Context, total: int, desc: str, initial: int = 0):
    return progress_bar(total, desc, quiet=ctx.quiet, initial=initial)


def _ticker(bar):
    def tick(iteration, info):
        bar.update(1)
        return False
    return tick


def _model_digest(G) -> str:
    try:
        from .digest import weights_digest
    except ImportError:  # pragma: no cover - digest.py is part of the package
        log.warning("mgan_training.digest is missing: model_sha256 left empty")
        return ""
    return weights_digest(G.state_dict())


def _fit_config(ctx: _Context):
    from .fit import FitConfig
    a = ctx.args
    return FitConfig(iterations=a.iters, strategy=a.strategy, optimizer=a.optimizer,
                     lr=a.lr if a.lr is not None else 0.02, pixel_weight=a.pixel_weight,
                     feature_weight=a.feature_weight, clamps=ctx.clamps, init=a.init,
                     select_iterations=a.select_iters, precision=ctx.precision,
                     channels_last=a.channels_last, seed=a.seed, feature_views=a.feature_views,
                     coverage_weight=a.coverage, coverage_sigma=a.refine_sigma)


def _latent_record(ctx: _Context, job: _Job | None, code, maps, loss, extra) -> Latent:
    w, noise = code.numpy()
    cap = job.capture.select(job.fit_idx) if job is not None else None
    return Latent(w_plus=w, noise=noise, model=ctx.model_path.stem if ctx.model_path else "",
                  model_sha256=ctx.model_sha256, maps=maps[None], loss=loss, seed=ctx.args.seed,
                  camera_pos=cap.camera_pos if cap else None, light_pos=cap.light_pos if cap else None,
                  light_power=cap.light_power if cap else None,
                  image_size=cap.image_size if cap else None,
                  extra={**clamps_extra(ctx.clamps),
                         **{k: np.asarray(v) for k, v in extra.items()}})


def _fit_one(ctx: _Context, job: _Job) -> tuple[int, str]:
    """Fit one capture and write its outputs. Returns ``(status code, summary line)``."""
    import torch

    from . import fit as F

    args = ctx.args
    out = job.out
    begin_incomplete(out, PROG, job.mode)   # removed when every output is written
    t_start = time.perf_counter()
    fit_cap = job.capture.select(job.fit_idx)
    views = F.Views.from_capture(fit_cap, ctx.device)
    report: dict = {"format": REPORT_FORMAT, "format_version": 1, "capture": str(job.path),
                    "name": job.name, "prior": args.prior, "stages": []}
    status, message, latent_maps = "done", "", None
    embed_report = None
    history: dict = {}
    torch.manual_seed(args.seed)

    if args.prior == "gan":
        G = ctx.G
        cfg = _fit_config(ctx)
        starts = ctx.starts
        if args.init_maps and job.resume is None:   # a resumed fit continues its own latent
            init_path = args.init_maps.replace("{capture}", job.name)
            init = job.init_maps
            bar = _progress(ctx, args.embed_iters * 3, f"{job.name} embed")
            res = F.embed_maps(G, init, F.EmbedConfig(iterations=args.embed_iters, clamps=ctx.clamps,
                                                      precision=ctx.precision, seed=args.seed),
                               start=ctx.starts["mean"] if ctx.starts else None,
                               callback=_ticker(bar), abort=ctx.abort)
            bar.close()
            embed_report = {"maps": init_path, "iterations": args.embed_iters,
                            "spaces": {r.space: {"map_rmse": r.map_rmse, "loss": r.loss}
                                       for r in res}}
            starts = {"init_maps": F.LatentCode(res[-1].latent.w_plus, res[-1].latent.noise, "init_maps")}
        resume_state = job.resume
        bar = _progress(ctx, cfg.iterations, job.name, resume_state.iteration if resume_state else 0)

        def save_snapshot(state):
            k = int(np.argmin(state.best_loss)) if len(state.rows) > 1 else 0
            code = F.latent_from_numpy(state.best_w_plus[k:k + 1], [b[k:k + 1] for b in state.best_noise])
            maps = F.decode_latent(G, code, ctx.clamps)
            save_latent(out / "latent.npz", _latent_record(
                ctx, job, code, maps, state.best_loss[k],
                {"fit_iterations": state.iteration, "best_iteration": state.best_iteration[k]}))
            save_state(out / STATE_FILE, state, _provenance(ctx, job))

        def callback(it, info):
            bar.update(1)
            if bar.disable is False:
                bar.set_postfix_str(f"{info['stage']} loss {min(info['loss']):.4g} "
                                    f"pix {min(info['pixel']):.4g} best {info['best_loss']:.4g}")
            elif (it + 1) % args.save_every == 0 and not ctx.quiet:
                log.info("%s: iteration %d/%d, pixel MSE %.5g", job.name, it + 1, cfg.iterations,
                         min(info["pixel"]))
            if (it + 1) % args.save_every == 0:
                save_snapshot(info["snapshot"]())
            return False

        result = F.fit_latent(G, views, cfg, ctx.extractor, None if resume_state else starts,
                              callback=callback, abort=ctx.abort, resume=resume_state)
        bar.close()
        save_snapshot(result.state)
        status, message = result.status, result.message
        maps = result.maps
        latent_maps = maps
        history = result.history
        report["start"] = {"chosen": result.start, **result.selection}
        report["best"] = {"iteration": result.best_iteration, "pixel_mse": result.best_loss}
        report["stages"].append({"stage": "latent", "resolution": views.resolution,
                                 "iterations": result.iterations, "seconds": result.seconds,
                                 "seconds_per_iteration": result.seconds_per_iteration,
                                 "coverage_weight": cfg.coverage_weight,
                                 "status": result.status})
        if resume_state is not None:
            report["resumed_from"] = resume_state.iteration
        if embed_report:
            report["init_maps"] = embed_report
    else:
        cfg = F.PixelFitConfig(iterations=args.iters, lr=args.lr if args.lr is not None else 0.01,
                               pixel_weight=args.pixel_weight, feature_weight=args.feature_weight,
                               clamps=ctx.clamps, precision=ctx.precision,
                               channels_last=args.channels_last, seed=args.seed)
        init = job.init_maps
        bar = _progress(ctx, cfg.iterations, f"{job.name} per-pixel")
        result = F.fit_pixels(views, cfg, ctx.extractor, init, abort=ctx.abort,
                              callback=_ticker(bar))
        bar.close()
        status, message, maps, history = result.status, result.message, result.maps, result.history
        report["best"] = {"iteration": result.best_iteration, "pixel_mse": result.best_loss}
        report["stages"].append({"stage": "per-pixel", "resolution": views.resolution,
                                 "iterations": result.iterations, "seconds": result.seconds,
                                 "seconds_per_iteration": result.seconds_per_iteration,
                                 "status": result.status})

    # post-refinement and higher resolutions (pixel loss only, as the newer code)
    capture_final = job.capture
    if status == "done":
        plan = []
        if args.refine > 0:
            plan.append((views.resolution, args.refine, "refine"))
        if args.out_res:
            r = views.resolution
            while r < args.out_res:
                r *= 2
                plan.append((min(r, args.out_res), args.out_res_iters, f"refine-{min(r, args.out_res)}"))
        for res, iters, name in plan:
            if iters <= 0 and res == maps.shape[-1]:
                continue
            cap_r = job.capture if res == job.capture.resolution else load_capture(job.path, res)
            v_r = F.Views.from_capture(cap_r.select(job.fit_idx), ctx.device)
            start = F.upsample_maps(maps, res)
            bar = _progress(ctx, iters, f"{job.name} {name}")
            selection = None
            if name == "refine":
                r_cfg = F.refine_config(iters, ctx.clamps, prior_weight=args.refine_prior,
                                        coverage_weight=args.refine_coverage,
                                        coverage_sigma=args.refine_sigma,
                                        coverage_groups=args.refine_groups, seed=args.seed)
                if args.refine_select and len(v_r) >= 3 and (r_cfg.prior_weight or
                                                             r_cfg.coverage_weight):
                    if not ctx.quiet:
                        log.info("%s: choosing the refinement (regularized or plain, the last "
                                 "fitted view held back)", job.name)
                    r_cfg, selection = F.choose_refinement(v_r, start, r_cfg, abort=ctx.abort)
                    log.info("%s: refinement chosen by the held-back view %s: %s (RMSE %s)",
                             job.name, selection["holdback"], selection["chosen"],
                             ", ".join(f"{k} {v:.4f}" for k, v in selection["rmse"].items()))
            else:   # the higher resolutions: the pixel loss alone, as the newer official code
                r_cfg = F.PixelFitConfig(iterations=iters, lr=0.01, feature_weight=0.0,
                                         clamps=ctx.clamps, seed=args.seed)
            rr = F.fit_pixels(v_r, r_cfg, None, start, abort=ctx.abort, stage=name,
                              callback=_ticker(bar))
            bar.close()
            maps, capture_final = rr.maps, cap_r
            report["stages"].append({"stage": name, "resolution": res, "iterations": rr.iterations,
                                     "seconds": rr.seconds,
                                     "pixel_mse_before": F.image_loss(start, v_r, ctx.clamps),
                                     "pixel_mse_after": rr.best_loss, "status": rr.status,
                                     "prior_weight": r_cfg.prior_weight,
                                     "coverage_weight": r_cfg.coverage_weight,
                                     "coverage_sigma": r_cfg.coverage_sigma,
                                     "coverage_groups": r_cfg.coverage_groups,
                                     **({"selection": selection} if selection else {})})
            if rr.status != "done":
                status, message = rr.status, rr.message
                break

    # evaluation and files (numpy renderer, the runtime's metrics)
    renders, metrics = evaluate(maps, capture_final, job.fit_idx, job.hold_idx, ctx.clamps)
    if latent_maps is not None and len(report["stages"]) > 1:
        _, metrics_latent = evaluate(latent_maps, job.capture, job.fit_idx, job.hold_idx, ctx.clamps)
        report["metrics_latent"] = metrics_latent
        write_maps(out / "maps_latent", latent_maps, both=False)
    write_maps(out / "maps", maps)
    held = [i in job.hold_idx for i in range(capture_final.num_views)]
    for i, name in enumerate(capture_final.names):
        if i not in job.fit_idx and i not in job.hold_idx:
            continue
        write_image(out / "renders" / f"{name}.png", renders[i])
        write_image(out / "renders" / f"{name}_vs_photo.png",
                    image_grid([[capture_final.images[i], renders[i]]]))
    used = sorted(job.fit_idx + job.hold_idx)
    write_image(out / "summary.png", summary_image(
        maps, capture_final.images[used], renders[used], [held[i] for i in used],
        history.get("pixel", []), names=[capture_final.names[i] for i in used]))
    wall = time.perf_counter() - t_start
    iters = sum(s.get("iterations", 0) for s in report["stages"][:1])
    report.update({
        "status": status, "message": message,
        "settings": {k: v for k, v in vars(args).items() if k not in ("captures",)},
        "model": None if ctx.G is None else {
            "path": str(ctx.model_path), "sha256": ctx.model_sha256,
            "config": ctx.G.config.to_dict()},
        "features": {"kind": getattr(ctx.extractor, "kind", "none"),
                     "source": getattr(ctx.extractor, "source", "pixel loss only"),
                     "weight": _feature_weight(ctx)},
        "fit_config": _cfg_dict(cfg),
        "views": {"fitted": [job.capture.names[i] for i in job.fit_idx],
                  "holdout": [job.capture.names[i] for i in job.hold_idx]},
        "resolution": int(maps.shape[-1]),
        "metrics": metrics,
        "loss": {"total": history.get("loss", []), "pixel": history.get("pixel", []),
                 "feature": history.get("feature", []), "phase": history.get("phase", [])},
        "iterations": iters,
        "wall_seconds": wall,
        "seconds_per_iteration": report["stages"][0]["seconds_per_iteration"],
        "device": str(ctx.device), "precision": ctx.precision,
        "precision_reason": ctx.precision_reason, "torch": torch.__version__,
        "threads": torch.get_num_threads(), "cpu": cpu_kernels(), "allocator": ctx.allocator,
        "rank": ctx.rank,
    })
    write_json(out / "report.json", jsonable(report))
    from mgan_runtime.viewer import write_fit_viewer  # OUT/<capture>/index.html
    write_fit_viewer(out, maps, capture_final, renders, job.fit_idx, job.hold_idx,
                     jsonable(report), ctx.clamps, metrics=jsonable(metrics))
    finish_incomplete(out, PROG)
    fit_m = metrics.get("fitted", {}).get("mean_rmse")
    hold_m = metrics.get("holdout", {}).get("mean_rmse")
    line = (f"{job.name}: {status}, {iters} iterations in {wall:.1f} s "
            f"({report['seconds_per_iteration']:.3f} s/it), fit RMSE {fit_m:.4f}"
            + (f", held-out RMSE {hold_m:.4f}" if hold_m is not None else "") + f" -> {out}")
    code = {"done": 0, "stopped": 130, "nan": 2}.get(status, 2)
    if status == "nan":
        line = f"{job.name}: {message}; outputs written to {out}"
    return code, line


def _feature_weight(ctx):
    from .vgg import DEFAULT_FEATURE_WEIGHTS
    if ctx.args.feature_weight is not None:
        return ctx.args.feature_weight
    return DEFAULT_FEATURE_WEIGHTS.get(getattr(ctx.extractor, "kind", ""), 0.0)


def _cfg_dict(cfg) -> dict:
    if hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    import dataclasses
    d = dataclasses.asdict(cfg)
    d["clamps"] = cfg.clamps.to_dict()
    return d


def _maps_name(path: str) -> str:
    p = Path(path)
    return p.stem if p.is_file() else p.resolve().name


def _embed_only(ctx: _Context) -> int:
    from . import fit as F
    args = ctx.args
    G = ctx.G
    target = load_maps(args.embed, G.config.resolution)
    name = _maps_name(args.embed)
    out = Path(args.out) / name
    bar = _progress(ctx, args.embed_iters * 3, f"{name} embed")
    res = F.embed_maps(G, target, F.EmbedConfig(iterations=args.embed_iters, clamps=ctx.clamps,
                                                 precision=ctx.precision, seed=args.seed),
                       start=ctx.starts["mean"], callback=_ticker(bar),
                       abort=ctx.abort)
    bar.close()
    begin_incomplete(out, PROG, ctx.embed_mode)
    rows = [list(maps_to_images(target).values())]
    for r in res:
        write_maps(out / f"maps_{r.space.replace('+', 'plus')}", r.maps, both=False)
        rows.append(list(maps_to_images(r.maps).values()))
    save_latent(out / "latent.npz", _latent_record(ctx, None, res[-1].latent, res[-1].maps,
                                                   res[-1].loss, {"space": res[-1].space}))
    write_image(out / "summary.png", image_grid(rows))
    report = {"format": "mgan-embed-report", "format_version": 1, "maps": args.embed,
              "model": {"path": str(ctx.model_path), "sha256": ctx.model_sha256},
              "iterations_per_space": args.embed_iters,
              "map_rmse": {r.space: r.map_rmse for r in res},
              "loss": {r.space: r.loss for r in res},
              "seconds": {r.space: r.seconds for r in res}}
    write_json(out / "embed.json", jsonable(report))
    finish_incomplete(out, PROG)
    if not ctx.quiet:
        print(f"{PROG}: embedded {args.embed} -> {out}")
        print("  space  albedo  normal  rough   spec    mean   (map RMSE)")
        for r in res:
            m = r.map_rmse
            print(f"  {r.space:<5}  {m['albedo']:.4f}  {m['normal']:.4f}  {m['roughness']:.4f}  "
                  f"{m['specular']:.4f}  {m['mean']:.4f}")
    return 2 if ctx.abort.is_set() else 0


# what a fit folder written before owner files existed can hold: only these count as ours
LEGACY_FIT_FILES = ("latent.npz", STATE_FILE, "report.json", "summary.png", "index.html",
                    "embed.json", "embedding.png")
LEGACY_FIT_FOLDERS = ("maps", "maps_latent", "renders", "maps16")


def _legacy_fit(out: Path) -> list[str] | None:
    """A fit folder written before owner files existed (its report or fit state says so):
    the files mgan-fit writes there. Anything else in it counts as the user's."""
    rep = out / "report.json"
    try:
        ours = rep.is_file() and json.loads(rep.read_text(encoding="utf-8")).get(
            "format") in (REPORT_FORMAT, "mgan-embed-report")
    except (OSError, ValueError, AttributeError):
        ours = False
    if not (ours or (out / STATE_FILE).is_file()):
        return None
    return [f for f in files_under(out)
            if f in LEGACY_FIT_FILES or f.split("/", 1)[0] in LEGACY_FIT_FOLDERS]


def _check_out(out: Path, args, inputs=()) -> str:
    """May mgan-fit write ``out`` (a capture's result folder)? See mgan_runtime.outputs."""
    try:
        return check_target(out, PROG, force=args.force, resume=args.resume, inputs=inputs,
                            legacy=_legacy_fit)
    except MganError as e:
        if args.resume or args.force or "pass --force" not in str(e):
            raise
        raise MganError(f"{out}: holds results already: pass --resume to continue them or "
                        f"--force to overwrite them") from None


def _provenance(ctx: _Context, job: _Job) -> dict:
    """What a fit depends on: a resumed fit must have been made with the same."""
    a = ctx.args
    return {"model_sha256": ctx.model_sha256, "model": str(ctx.model_path or ""),
            "prior": a.prior, "resolution": int(job.capture.resolution),
            "views": [job.capture.names[i] for i in job.fit_idx],
            "holdout": [job.capture.names[i] for i in job.hold_idx],
            "pixel_weight": a.pixel_weight, "feature_weight": _feature_weight(ctx),
            "features": getattr(ctx.extractor, "kind", "none"),
            "clamps": ctx.clamps.to_dict(), "strategy": a.strategy, "optimizer": a.optimizer,
            "lr": a.lr}


def _check_provenance(ctx: _Context, job: _Job) -> None:
    """Refuse ``--resume`` of a state made by another model, views or loss settings."""
    if job.resume is None:
        return
    mine = _provenance(ctx, job)
    saved = job.provenance
    if saved is None:   # a state of an older version: the latent names its model
        try:
            from mgan_runtime.latent import load_latent
            lat = load_latent(job.out / "latent.npz")
            saved = {"model_sha256": lat.model_sha256}
        except MganError:
            return
    labels = {"model_sha256": "model weights", "views": "--views", "holdout": "--holdout",
              "resolution": "--resolution", "prior": "--prior", "features": "feature loss",
              "pixel_weight": "--pixel-weight", "feature_weight": "--feature-weight",
              "clamps": "--clamps", "strategy": "--strategy", "optimizer": "--optimizer",
              "lr": "--lr"}
    diffs = []
    for key, label in labels.items():
        if key in saved and saved[key] != mine[key]:
            old, new = saved[key], mine[key]
            if key == "model_sha256":
                old = f"{str(old)[:12]} ({saved.get('model') or '?'})"
                new = f"{str(new)[:12]} ({mine['model']})"
            diffs.append(f"{label} {old} then, {new} now")
    if diffs:
        raise MganError(f"{job.out}: cannot --resume: the saved fit was made with other "
                        f"settings: {'; '.join(diffs)} (use the same ones, or --force to start "
                        f"over)")


def _prepare_jobs(args, resolution: int) -> list[_Job]:
    paths = expand_captures(args.captures)
    here = Path(args.out).resolve()
    for p in paths:
        folder = (p.parent if p.is_file() else p).resolve()
        if folder == here:
            raise MganError(f"--out {args.out} is the capture {p}: its files would be "
                            f"overwritten; choose another --out")
    jobs, names = [], {}
    for p in paths:
        name = capture_name(p)
        if name in names:
            raise CaptureError(f"two captures are named {name!r} ({names[name]} and {p}): fit them "
                               f"into different --out folders")
        names[name] = p
        cap = load_capture(p, resolution)
        fit_idx, hold_idx = select_views(cap.num_views, args.views, args.holdout, str(p))
        out = Path(args.out) / name
        folders = [q.parent if q.is_file() else q for q in paths]
        for q in folders:
            if q.resolve() == out.resolve() or out.resolve() in q.resolve().parents:
                raise MganError(f"--out {args.out}: the results of {name} would go to {out}, "
                                f"which {'is' if q.resolve() == out.resolve() else 'holds'} "
                                f"the capture folder {q}; its files are never overwritten: "
                                f"choose another --out")
        mode = _check_out(out, args, folders)
        job = _Job(name, p, cap, fit_idx, hold_idx, out, mode=mode)
        if args.init_maps:      # read now: a missing file must not leave an empty OUT/<name>/
            job.init_maps = load_maps(args.init_maps.replace("{capture}", name), resolution)
        if args.resume:
            state_file = out / STATE_FILE
            if args.prior == "gan" and state_file.is_file():
                job.resume = load_state(state_file)
                job.provenance = state_provenance(state_file)
                rep = out / "report.json"
                if rep.is_file():
                    prev = read_json(rep, MganError)
                    # only a complete output is skipped: a run killed after its report but
                    # before its last file left the folder marked incomplete, and is redone
                    if (prev.get("status") == "done" and job.resume.iteration >= args.iters
                            and state_of(out) == "complete"):
                        job.skip = f"already fitted ({job.resume.iteration} iterations)"
        jobs.append(job)
    return jobs


def _run(args) -> int:
    check_args(args)
    clamps = clamps_of(args)
    import torch

    from . import fit as F
    from .vgg import load_feature_extractor
    torch.set_num_threads(_threads(args.threads))
    allocator = retain_freed_memory()     # the same large tensors at every iteration: reuse them
    log.info("allocator: %s", allocator)
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    rank = int(os.environ.get("RANK", "0") or 0)
    device = F.resolve_device(args.device)
    if device.type == "cuda" and world > 1 and device.index is None:
        import torch
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0") or 0))

    G, ckpt_latents, model_path, sha = None, None, None, ""
    if args.prior == "gan" or args.embed:
        from .checkpoint import generator_from_checkpoint, load_checkpoint
        model_path = resolve_model_path(args.model)
        ckpt = load_checkpoint(model_path)
        G = generator_from_checkpoint(ckpt, source=str(model_path)).to(device).eval().requires_grad_(False)
        ckpt_latents = ckpt.get("latents") or {}
        sha = _model_digest(G)
        del ckpt
        if args.resolution is not None and args.resolution != G.config.resolution:
            raise MganError(f"--resolution {args.resolution}: the model makes "
                            f"{G.config.resolution}x{G.config.resolution} maps (use --out-res for more)")
    resolution = args.resolution or (G.config.resolution if G is not None else 256)
    embed_mode = "new"
    if args.embed:
        load_maps(args.embed, G.config.resolution)          # readable maps, before any work
        embed_mode = _check_out(Path(args.out) / _maps_name(args.embed), args, [args.embed])
    jobs = [] if args.embed else _prepare_jobs(args, resolution)   # all validated before any work
    use_features = not (args.feature_weight == 0) and not args.embed
    extractor = load_feature_extractor(args.vgg, pool=args.vgg_pool) if use_features else None
    ctx = _Context(args=args, device=device, precision=args.precision, clamps=clamps,
                   extractor=extractor, G=G, ckpt_latents=ckpt_latents, model_path=model_path,
                   model_sha256=sha, quiet=args.quiet, rank=rank, allocator=allocator)
    ctx.embed_mode = embed_mode
    for job in jobs:                  # a refused --resume fails before the precision probe
        _check_provenance(ctx, job)
    # bf16 only where native and measured faster here, on this model and loss
    probe = F.precision_probe(G, extractor, device, channels_last=args.channels_last) \
        if G is not None and args.precision == "auto" else None
    ctx.precision, ctx.precision_reason = F.choose_precision(args.precision, device, resolution,
                                                             probe)
    F.log_precision(args.precision, ctx.precision, ctx.precision_reason)
    with _sigint_to(ctx.abort, quiet=args.quiet):
        if G is not None:
            names = ["mean"] if args.embed or args.init_maps or args.init == "mean" else \
                (["low_roughness"] if args.init == "low_roughness" else ["mean", "low_roughness"])
            if args.init_maps and "mean" not in names:
                names = ["mean"]
            ctx.starts = F.initial_latents(G, ckpt_latents, names=names, seed=args.seed)
        if args.embed:
            return _embed_only(ctx)
        worst = 0
        mine = [j for i, j in enumerate(jobs) if i % world == rank]
        for job in mine:
            if job.skip:
                if not args.quiet:
                    print(f"{PROG}: {job.name}: {job.skip}, skipped")
                continue
            if ctx.abort.is_set():
                break
            code, line = _fit_one(ctx, job)
            if code == 2:
                print(f"{PROG}: error: {line}", file=sys.stderr)
            elif not args.quiet:
                print(f"{PROG}: {line}")
            worst = max(worst, code) if code != 130 else 130
            if code == 130:
                print(f"{PROG}: interrupted; the best latent is saved, continue with --resume",
                      file=sys.stderr)
                break
        return worst


def auto_threads() -> int:
    """CPU cores not busy now, measured over 0.3 s from ``/proc/stat`` (not the load average,
    which still counts a job that ended a minute ago), at least 1."""
    from mgan_runtime.sysinfo import free_cores
    # ranks of one torchrun job on this host decide at the same moment: share the free cores
    return free_cores(processes=int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))


def _threads(value: str) -> int:
    if value == "auto":
        n = auto_threads()
        log.info("using %d of %d CPU thread(s) (--threads auto: the cores not busy now)", n,
                 os.cpu_count() or 1)
        return n
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise MganError(f"--threads must be auto or an integer >= 1, found {value!r}")
    return n


class _sigint_to:
    """Context: the first Ctrl-C sets ``event`` (the fit stops after its iteration and saves);
    a second one interrupts at once. Only installed in the main thread."""

    def __init__(self, event: threading.Event, quiet: bool = False):
        self.event = event
        self.quiet = quiet
        self.old = None

    def _handler(self, signum, frame):
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()
        print(f"\n{PROG}: stopping after this iteration and saving (Ctrl-C again to quit now)",
              file=sys.stderr)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        return False


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mgan-fit``; returns the exit status (0; 2 on bad input or NaN; 130 on
    Ctrl-C)."""
    args = parse_cli(PROG, build_parser(), list(sys.argv[1:] if argv is None else argv))
    if isinstance(args, int):
        return args
    setup_logging(args.verbose, args.quiet or not args.verbose)
    return run_cli(PROG, lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
