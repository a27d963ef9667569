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
import torch

from mgan_runtime.capture import Capture, load_capture
from mgan_runtime.cliutil import parse_cli, progress_bar, run_cli, setup_logging
from mgan_runtime.errors import CaptureError, MganError
from mgan_runtime.fileio import jsonable, read_json, write_image, write_json
from mgan_runtime.latent import WRAP_KEY, Latent, clamps_extra, load_latent, save_latent
from mgan_runtime.mapio import load_maps, maps_to_images
from mgan_runtime.maps import Clamps
from mgan_runtime.outputs import (
    begin_incomplete,
    check_target,
    files_under,
    finish_incomplete,
    state_of,
)
from mgan_runtime.preview import image_grid
from mgan_runtime.sysinfo import free_cores, retain_freed_memory
from mgan_runtime.viewer import write_fit_viewer

from .device import choose_precision, cpu_kernels, log_precision, resolve_device
from .digest import weights_digest
from .fit import (
    EmbedConfig,
    FitOptions,
    FitReport,
    decode_latent,
    embed_maps,
    fit_capture,
    initial_latents,
    latent_from_numpy,
    load_fit_model,
    precision_probe,
)
from .fit.inputs import capture_name, expand_captures, select_views
from .fit.outputs import summary_image, write_maps
from .fit.pipeline import feature_weight_of, start_names
from .fit.state import STATE_FILE, load_state, save_state, state_provenance
from .fit_args import PROG, build_parser, check_args, clamps_of
from .vgg import load_feature_extractor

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


@dataclass
class _Context:
    args: argparse.Namespace
    device: torch.device
    precision: str
    clamps: Clamps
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


def _options(ctx: _Context, job: _Job) -> FitOptions:
    """The :class:`FitOptions` of mgan-fit's arguments for one capture."""
    a = ctx.args
    return FitOptions(views=tuple(job.fit_idx), holdout=tuple(job.hold_idx),
                      resolution=a.resolution, prior=a.prior, iterations=a.iters,
                      strategy=a.strategy, optimizer=a.optimizer, lr=a.lr, init=a.init,
                      select_iterations=a.select_iters, embed_iterations=a.embed_iters,
                      refine=a.refine, refine_prior=a.refine_prior,
                      refine_prior_maps=a.refine_prior_maps,
                      refine_coverage=a.refine_coverage, refine_select=a.refine_select,
                      refine_sigma=a.refine_sigma, refine_groups=a.refine_groups,
                      refine_seam=a.refine_seam, coverage=a.coverage, noise_reg=a.noise_reg,
                      out_res=a.out_res,
                      out_res_iters=a.out_res_iters,
                      pixel_weight=a.pixel_weight, feature_weight=a.feature_weight,
                      feature_views=a.feature_views, vgg=a.vgg, vgg_pool=a.vgg_pool,
                      clamps=ctx.clamps, device=str(ctx.device), precision=ctx.precision,
                      channels_last=a.channels_last, seed=a.seed, tileable=a.tileable)


# ---------------------------------------------------------------------------------------------
# One capture: fit_capture, then the files


class _Progress:
    """mgan-fit's callback of :func:`fit_capture`: a bar per stage (on a terminal), and in the
    latent fit the best latent saved every ``--save-every`` iterations."""

    def __init__(self, ctx: _Context, job: _Job):
        self.ctx, self.job = ctx, job
        self.bar_key, self.bar = None, None  # (stage, seam weight) of the open bar

    def __call__(self, stage: str, it: int, info: dict) -> bool:
        key = (stage, info.get("seam_weight"))           # --tileable refines once per weight
        if key != self.bar_key:
            self.close()
            desc = self.job.name if stage == "latent" else f"{self.job.name} {stage}"
            if key[1] is not None:
                desc += f" (seam weight {key[1]:g})"
            self.bar = progress_bar(info["total"], desc, quiet=self.ctx.quiet, initial=it)
            self.bar_key = key
        self.bar.update(1)
        if stage == "latent":
            every = self.ctx.args.save_every
            if self.bar.disable is False:
                self.bar.set_postfix_str(f"{info['stage']} loss {min(info['loss']):.4g} "
                                         f"pix {min(info['pixel']):.4g} "
                                         f"best {info['best_loss']:.4g}")
            elif (it + 1) % every == 0 and not self.ctx.quiet:
                log.info("%s: iteration %d/%d, pixel MSE %.5g", self.job.name, it + 1,
                         info["total"], min(info["pixel"]))
            if (it + 1) % every == 0:
                _save_snapshot(self.ctx, self.job, info["snapshot"]())
        return False

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _latent_record(ctx: _Context, job: _Job | None, code, maps, loss, extra) -> Latent:
    w, noise = code.numpy()
    cap = job.capture.select(job.fit_idx) if job is not None else None
    return Latent(w_plus=w, noise=noise, model=ctx.model_path.stem if ctx.model_path else "",
                  model_sha256=ctx.model_sha256, maps=maps[None], loss=loss, seed=ctx.args.seed,
                  camera_pos=cap.camera_pos if cap else None,
                  light_pos=cap.light_pos if cap else None,
                  light_power=cap.light_power if cap else None,
                  image_size=cap.image_size if cap else None,
                  extra={**clamps_extra(ctx.clamps),
                         **({WRAP_KEY: np.asarray(True)} if job is not None and ctx.args.tileable
                            else {}),
                         **{k: np.asarray(v) for k, v in extra.items()}})


def _save_snapshot(ctx: _Context, job: _Job, state) -> None:
    """latent.npz (the best latent of the state) and fit_state.npz."""
    k = int(np.argmin(state.best_loss)) if len(state.rows) > 1 else 0
    code = latent_from_numpy(state.best_w_plus[k:k + 1], [b[k:k + 1] for b in state.best_noise])
    maps = decode_latent(ctx.G, code, ctx.clamps)
    save_latent(job.out / "latent.npz", _latent_record(
        ctx, job, code, maps, state.best_loss[k],
        {"fit_iterations": state.iteration, "best_iteration": state.best_iteration[k]}))
    save_state(job.out / STATE_FILE, state, _provenance(ctx, job))


def _fit_one(ctx: _Context, job: _Job) -> tuple[int, str]:
    """Fit one capture and write its outputs. Returns ``(status code, summary line)``."""
    out = job.out
    begin_incomplete(out, PROG, job.mode)   # removed when every output is written
    t_start = time.perf_counter()
    progress = _Progress(ctx, job)
    try:
        rec = fit_capture(job.capture, ctx.G, _options(ctx, job), callback=progress,
                          abort=ctx.abort, resume=job.resume, init_maps=job.init_maps,
                          starts=ctx.starts, extractor=ctx.extractor)
    finally:
        progress.close()
    if rec.state is not None:
        _save_snapshot(ctx, job, rec.state)
    _write_results(out, rec)
    report = _report(ctx, job, rec, time.perf_counter() - t_start)
    write_json(out / "report.json", jsonable(report))
    write_fit_viewer(out, rec.maps, rec.capture, rec.renders, rec.fitted, rec.holdout,
                     jsonable(report), ctx.clamps, metrics=jsonable(rec.metrics))
    finish_incomplete(out, PROG)
    fit_m = rec.metrics.get("fitted", {}).get("mean_rmse")
    hold_m = rec.metrics.get("holdout", {}).get("mean_rmse")
    line = (f"{job.name}: {rec.status}, {rec.iterations} iterations in "
            f"{report['wall_seconds']:.1f} s ({rec.seconds_per_iteration:.3f} s/it), "
            f"fit RMSE {fit_m:.4f}"
            + (f", held-out RMSE {hold_m:.4f}" if hold_m is not None else "") + f" -> {out}")
    code = {"done": 0, "stopped": 130, "nan": 2}.get(rec.status, 2)
    if rec.status == "nan":
        line = f"{job.name}: {rec.message}; outputs written to {out}"
    return code, line


def _write_results(out: Path, rec: FitReport) -> None:
    """maps/, maps_latent/, renders/ and summary.png of a fit."""
    if rec.metrics_latent is not None:
        write_maps(out / "maps_latent", rec.latent_maps, both=False)
    write_maps(out / "maps", rec.maps)
    cap = rec.capture
    for i, name in enumerate(cap.names):
        if i not in rec.fitted and i not in rec.holdout:
            continue
        write_image(out / "renders" / f"{name}.png", rec.renders[i])
        write_image(out / "renders" / f"{name}_vs_photo.png",
                    image_grid([[cap.images[i], rec.renders[i]]]))
    held = [i in rec.holdout for i in range(cap.num_views)]
    used = sorted(rec.fitted + rec.holdout)
    write_image(out / "summary.png", summary_image(
        rec.maps, cap.images[used], rec.renders[used], [held[i] for i in used],
        rec.history.get("pixel", []), names=[cap.names[i] for i in used]))


def _report(ctx: _Context, job: _Job, rec: FitReport, wall: float) -> dict:
    """report.json: the fit's record and the run's settings, model, machine."""
    args = ctx.args
    report: dict = {"format": REPORT_FORMAT, "format_version": 1, "capture": str(job.path),
                    "name": job.name, "prior": rec.prior, "stages": rec.stages}
    if rec.start is not None:
        report["start"] = rec.start
    report["best"] = rec.best
    if rec.resumed_from is not None:
        report["resumed_from"] = rec.resumed_from
    if rec.init_maps is not None:
        report["init_maps"] = {"maps": args.init_maps.replace("{capture}", job.name),
                               **rec.init_maps}
    if rec.metrics_latent is not None:
        report["metrics_latent"] = rec.metrics_latent
    if rec.seams_latent is not None:
        report["seams_latent"] = rec.seams_latent
    h = rec.history
    report.update({
        "status": rec.status, "message": rec.message,
        "settings": {k: v for k, v in vars(args).items() if k not in ("captures",)},
        "model": None if ctx.G is None else {
            "path": str(ctx.model_path), "sha256": ctx.model_sha256,
            "config": ctx.G.config.to_dict()},
        "features": rec.features,
        "fit_config": rec.fit_config,
        "views": rec.view_names,
        "resolution": rec.resolution,
        "metrics": rec.metrics,
        "seams": rec.seams,
        "loss": {"total": h.get("loss", []), "pixel": h.get("pixel", []),
                 "feature": h.get("feature", []), "phase": h.get("phase", [])},
        "iterations": rec.iterations,
        "wall_seconds": wall,
        "seconds_per_iteration": rec.seconds_per_iteration,
        "device": str(ctx.device), "precision": ctx.precision,
        "precision_reason": ctx.precision_reason, "torch": torch.__version__,
        "threads": torch.get_num_threads(), "cpu": cpu_kernels(), "allocator": ctx.allocator,
        "rank": ctx.rank,
    })
    return report


# ---------------------------------------------------------------------------------------------
# --embed MAPS


def _maps_name(path: str) -> str:
    p = Path(path)
    return p.stem if p.is_file() else p.resolve().name


def _ticker(bar):
    def tick(iteration, info):
        bar.update(1)
        return False
    return tick


def _embed_only(ctx: _Context) -> int:
    args = ctx.args
    G = ctx.G
    target = load_maps(args.embed, G.config.resolution)
    name = _maps_name(args.embed)
    out = Path(args.out) / name
    bar = progress_bar(args.embed_iters * 3, f"{name} embed", quiet=ctx.quiet)
    res = embed_maps(G, target, EmbedConfig(iterations=args.embed_iters, clamps=ctx.clamps,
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


# ---------------------------------------------------------------------------------------------
# Output folders, resume


# what a fit folder written before owner files existed can hold: only these count as ours
LEGACY_FIT_FILES = ("latent.npz", STATE_FILE, "report.json", "summary.png", "index.html",
                    "embed.json", "embedding.png")
LEGACY_FIT_FOLDERS = ("maps", "maps_latent", "renders", "maps16")


def legacy_fit_files(out: Path) -> list[str] | None:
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
                            legacy=legacy_fit_files)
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
            "pixel_weight": a.pixel_weight,
            "feature_weight": feature_weight_of(a.feature_weight, ctx.extractor),
            "features": getattr(ctx.extractor, "kind", "none"),
            "clamps": ctx.clamps.to_dict(), "strategy": a.strategy, "optimizer": a.optimizer,
            "lr": a.lr, "tileable": bool(a.tileable)}


PROVENANCE_LABELS = {"model_sha256": "model weights", "views": "--views",
                     "holdout": "--holdout", "resolution": "--resolution", "prior": "--prior",
                     "features": "feature loss", "pixel_weight": "--pixel-weight",
                     "feature_weight": "--feature-weight", "clamps": "--clamps",
                     "strategy": "--strategy", "optimizer": "--optimizer", "lr": "--lr",
                     "tileable": "--tileable"}


def _check_provenance(ctx: _Context, job: _Job) -> None:
    """Refuse ``--resume`` of a state made by another model, views or loss settings."""
    if job.resume is None:
        return
    mine = _provenance(ctx, job)
    saved = job.provenance
    if saved is None:   # a state of an older version: the latent names its model
        try:
            saved = {"model_sha256": load_latent(job.out / "latent.npz").model_sha256}
        except MganError:
            return
    diffs = []
    for key, label in PROVENANCE_LABELS.items():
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
    folders = [q.parent if q.is_file() else q for q in paths]
    for p in paths:
        name = capture_name(p)
        if name in names:
            raise CaptureError(f"two captures are named {name!r} ({names[name]} and {p}): fit them "
                               f"into different --out folders")
        names[name] = p
        cap = load_capture(p, resolution)
        fit_idx, hold_idx = select_views(cap.num_views, args.views, args.holdout, str(p))
        out = Path(args.out) / name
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
            _load_resume(args, job)
        jobs.append(job)
    return jobs


def _load_resume(args, job: _Job) -> None:
    """The saved state of ``--resume``; a complete, finished fit is skipped."""
    state_file = job.out / STATE_FILE
    if args.prior != "gan" or not state_file.is_file():
        return
    job.resume = load_state(state_file)
    job.provenance = state_provenance(state_file)
    rep = job.out / "report.json"
    if rep.is_file():
        prev = read_json(rep, MganError)
        # only a complete output is skipped: a run killed after its report but before its
        # last file left the folder marked incomplete, and is redone
        if (prev.get("status") == "done" and job.resume.iteration >= args.iters
                and state_of(job.out) == "complete"):
            job.skip = f"already fitted ({job.resume.iteration} iterations)"


# ---------------------------------------------------------------------------------------------
# The run


def _load_model(args, device) -> tuple:
    """``(G, stored latents, checkpoint path, weights digest)``, or Nones without a model."""
    if not (args.prior == "gan" or args.embed):
        return None, None, None, ""
    G, ckpt_latents, model_path = load_fit_model(args.model, device)
    if args.resolution is not None and args.resolution != G.config.resolution:
        raise MganError(f"--resolution {args.resolution}: the model makes "
                        f"{G.config.resolution}x{G.config.resolution} maps (use --out-res for "
                        f"more)")
    return G, ckpt_latents, model_path, weights_digest(G.state_dict())


def _run(args) -> int:
    check_args(args)
    clamps = clamps_of(args)
    torch.set_num_threads(_threads(args.threads))
    allocator = retain_freed_memory()     # the same large tensors at every iteration: reuse them
    log.info("allocator: %s", allocator)
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    rank = int(os.environ.get("RANK", "0") or 0)
    device = resolve_device(args.device)
    if device.type == "cuda" and world > 1 and device.index is None:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0") or 0))
    G, ckpt_latents, model_path, sha = _load_model(args, device)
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
                   model_sha256=sha, quiet=args.quiet, rank=rank, allocator=allocator,
                   embed_mode=embed_mode)
    for job in jobs:                  # a refused --resume fails before the precision probe
        _check_provenance(ctx, job)
    # bf16 only where native and measured faster here, on this model and loss
    probe = precision_probe(G, extractor, device, channels_last=args.channels_last) \
        if G is not None and args.precision == "auto" else None
    ctx.precision, ctx.precision_reason = choose_precision(args.precision, device, resolution,
                                                           probe)
    log_precision(args.precision, ctx.precision, ctx.precision_reason)
    with _sigint_to(ctx.abort, quiet=args.quiet):
        if G is not None:
            names = ["mean"] if args.embed else start_names(args.init, bool(args.init_maps))
            ctx.starts = initial_latents(G, ckpt_latents, names=names, seed=args.seed)
        if args.embed:
            return _embed_only(ctx)
        return _fit_all(ctx, [j for i, j in enumerate(jobs) if i % world == rank])


def _fit_all(ctx: _Context, jobs: list[_Job]) -> int:
    """Fit this rank's captures in turn; the exit status of the worst."""
    worst = 0
    for job in jobs:
        if job.skip:
            if not ctx.quiet:
                print(f"{PROG}: {job.name}: {job.skip}, skipped")
            continue
        if ctx.abort.is_set():
            break
        code, line = _fit_one(ctx, job)
        if code == 2:
            print(f"{PROG}: error: {line}", file=sys.stderr)
        elif not ctx.quiet:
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
    args = parse_cli(build_parser(), list(sys.argv[1:] if argv is None else argv))
    if isinstance(args, int):
        return args
    setup_logging(args.verbose, args.quiet or not args.verbose)
    return run_cli(PROG, lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
