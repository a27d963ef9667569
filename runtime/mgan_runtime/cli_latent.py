"""``mgan-render`` sub-commands that work in latent space: sample, morph, vary, refine.

All of them run with onnxruntime and numpy only. sample, vary and refine write latents
(latent.npz) and maps; every command writes a picture (contact sheet, strip or comparison)
so that results can be looked at before they are used.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np

from .capture import PREVIEW_IMAGE_SIZE, load_capture
from .cli_common import (
    add_force,
    latent_maps,
    load_model,
    single_material,
    video_target,
    write_video_file,
)
from .cliutil import parse_index_list, progress_bar
from .errors import MganError
from .fileio import write_image, write_json
from .latent import (
    WRAP_KEY,
    Latent,
    clamps_extra,
    is_wrapped,
    latent_clamps,
    load_latent,
    save_latent,
)
from .mapio import save_maps
from .maps import MAP_NAMES, clamp
from .outputs import check_target, staged_output
from .preview import image_grid, material_row, view_metrics
from .render import render_flash
from .seams import close_seams, seam_scores, tile_score

log = logging.getLogger(__name__)

SHEET_IMAGE_SIZE = PREVIEW_IMAGE_SIZE  # cm: contact-sheet renders use the paper's synthetic layout
SHEET_MAX_ROWS = 64           # materials shown on a contact sheet (the rest are only written)


def _common(p: argparse.ArgumentParser, model_required: bool = True) -> None:
    p.add_argument("--out", required=True, help="output folder: missing, empty, or an earlier "
                   "output of this sub-command with --force (built beside it, renamed when "
                   "complete)")
    add_force(p)
    p.add_argument("--model", required=False,
                   help="model bundle made by mgan-export (default: MGAN_MODEL)"
                   + ("" if model_required else "; optional when the latent stores its maps"))
    p.add_argument("--image-size", type=float, default=SHEET_IMAGE_SIZE,
                   help=f"material width in cm of the preview renders (default "
                   f"{SHEET_IMAGE_SIZE})")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log details (providers, choices); -vv for debug")


def add_parsers(commands) -> None:
    """Add sample, morph, vary and refine to mgan-render's sub-parsers action ``commands``
    (each is ``mgan-render NAME``, with its own options only)."""
    p = commands.add_parser("sample", help="random materials from the model",
                            description="Random materials from the model: latents, maps and "
                            "a contact sheet of maps and renders.")
    p.add_argument("--seeds", default="0-7", help="seeds, e.g. 0-7 or 1,5,9 (default 0-7)")
    p.add_argument("--truncation", type=float, default=1.0,
                   help="psi: 1 = none, smaller = closer to the average material")
    p.add_argument("--noise", choices=("random", "zero"), default="random",
                   help="noise maps: random from the seed (default) or zero")
    p.add_argument("--tileable", action="store_true",
                   help="seamless materials: the synthesis with circular padding (the bundle's "
                   "synthesis_tileable.onnx), a wrap that still steps closed over its 2 lines "
                   "on each side; metrics.json gives each one's seam measure")
    _common(p)

    p = commands.add_parser("morph", help="interpolate two latents",
                            description="Interpolate two latents in W+ and noise (slerp in z "
                            "when both are samples), beside naive per-pixel interpolation of "
                            "their maps.")
    p.add_argument("a", help="first latent.npz")
    p.add_argument("b", help="second latent.npz")
    p.add_argument("--steps", type=int, default=9, help="frames including both ends")
    p.add_argument("--video", default="morph.mp4",
                   help="video file in OUT (default morph.mp4; '' for none)")
    _common(p)

    p = commands.add_parser("vary", help="variations of a material",
                            description="Variations of a material: mix the W+ rows of random "
                            "latents into its fine (or coarse) rows, or resample its noise.")
    p.add_argument("latent", help="latent.npz")
    p.add_argument("--seeds", default="0-7", help="seeds of the random latents")
    p.add_argument("--keep", choices=("coarse", "fine"), default="coarse",
                   help="which W+ rows of the material to keep (default coarse: the "
                   "structure stays, fine detail and colour vary)")
    p.add_argument("--mode", choices=("mix", "noise"), default="mix",
                   help="mix W+ rows (default) or resample the noise maps only")
    p.add_argument("--split", type=int, default=None,
                   help="first fine W+ row (default: num_ws // 2)")
    _common(p)

    p = commands.add_parser("refine", help="refine a latent's maps against a capture (numpy)",
                            description="Numpy post-refinement of a latent's maps against a "
                            "capture (L-BFGS-B, no torch).")
    p.add_argument("latent", help="latent.npz")
    p.add_argument("--capture", required=True, help="capture folder or its JSON file")
    p.add_argument("--views", default=None, help="views to fit, e.g. 0-6 (default all "
                   "but --holdout)")
    p.add_argument("--holdout", default=None, help="views to evaluate only, e.g. 7,8")
    p.add_argument("--iters", type=int, default=100, help="L-BFGS-B iterations")
    p.add_argument("--prior-weight", type=float, default=0.1,
                   help="weight of the term that keeps the maps near the generator's")
    _common(p, model_required=False)


# --------------------------------------------------------------------------------------------


def _seeds(text: str) -> list[int]:
    seeds = parse_index_list(text, "--seeds")
    if any(s < 0 for s in seeds):
        raise MganError(f"--seeds must be >= 0, found {text!r}")
    return seeds


def _synthesis(model, w_plus, noise, tileable: bool) -> tuple[np.ndarray, dict | None]:
    """The clamped maps ``[1, 9, R, R]`` of W+ and noise, and, for ``tileable``, what closing
    the wrap did (None where nothing was closed). The circular synthesis tiles by itself on
    nearly every sample, but its wrap lies on the grid of every up-sampling layer and now and
    then steps a little more than the inside (about 1 sample in 20 over TILEABLE_SCORE by up
    to 1.3); :func:`mgan_runtime.seams.close_seams` then ramps the step over the 2 lines on
    each side of the wrap (more only if needed), which changes nothing else."""
    maps = clamp(model.synthesis(w_plus, noise, tileable=tileable), model.clamps)
    if not tileable:
        return maps, None
    closed = close_seams(maps[0])
    if not closed.band:
        return maps, None
    out, b = clamp(closed.maps[None], model.clamps), closed.band
    before, after = tile_score(maps[0]), tile_score(out[0])
    if after >= before:                          # kept only where it does better
        return maps, None
    return out, {"band": b, "score_before": before, "score_after": after,
                 "rmse_change": float(np.sqrt(np.mean((out - maps) ** 2, dtype=np.float64)))}


def _latent_for(model, w_plus, noise, extra=None, wrapped=False, closed=None, **kw) -> Latent:
    """The latent of a made material; ``closed`` (from :func:`_synthesis`): its stored maps
    are the closed ones, so they, not W+, are authoritative ("refined")."""
    return Latent(w_plus, noise, model=model.name, model_sha256=model.model_sha256,
                  extra={**clamps_extra(model.clamps), **(extra or {}),
                         **({WRAP_KEY: np.asarray(True)} if wrapped else {}),
                         **({"refined": np.asarray(True), "seam_band": np.asarray(closed["band"])}
                            if closed else {})}, **kw)


def _save_material(folder: Path, lat: Latent, maps: np.ndarray, clamps,
                   closed: dict | None = None) -> dict:
    """latent.npz, maps/ and metrics.json (the seam measure of the maps, and what closing the
    wrap did, if it was closed) of one material; returns the seam measure."""
    save_latent(folder / "latent.npz", lat)
    save_maps(folder / "maps", maps, clamps=clamps)
    measure = seam_scores(clamp(maps, clamps))
    write_json(folder / "metrics.json", {"seams": measure,
                                         **({"seam_closed": closed} if closed else {})})
    return measure


def _target(args, name: str, *inputs) -> str:
    """Check ``--out`` for sub-command ``name`` before any work (see mgan_runtime.outputs)."""
    return check_target(args.out, f"mgan-render {name}", force=args.force,
                        inputs=[*inputs, args.model or os.environ.get("MGAN_MODEL")])


def _sample_z(model, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((1, model.z_dim)).astype(np.float32)


def sample_command(args) -> int:
    t0 = time.perf_counter()
    model = load_model(args.model)
    seeds = _seeds(args.seeds)
    if not 0.0 <= args.truncation <= 2.0:
        raise MganError(f"--truncation must be in [0, 2], found {args.truncation}")
    out = Path(args.out)
    if args.tileable and not model.has_tileable:
        raise MganError(f"--tileable: model {model.name} has no tileable synthesis graph "
                        f"(synthesis_tileable.onnx); export the bundle again with mgan-export")
    mode = _target(args, "sample")
    rows, measures, closed_seams = [], {}, {}
    with staged_output(out, "mgan-render sample", mode) as tmp:
        for seed in seeds:          # one material in memory at a time, written as it comes
            z = _sample_z(model, seed)
            w_plus = model.w_plus_from_z(z, args.truncation)
            rng = np.random.default_rng([seed, 1])
            noise = model.random_noise(rng) if args.noise == "random" else model.zero_noise()
            maps, closed = _synthesis(model, w_plus, noise, args.tileable)
            lat = _latent_for(model, w_plus, noise, maps=maps, seed=seed,
                              wrapped=args.tileable, closed=closed,
                              extra={"z": z, "truncation": np.array(args.truncation)})
            name = f"seed{seed:04d}"
            measures[name] = _save_material(tmp / name, lat, maps, model.clamps, closed)
            if closed:
                closed_seams[name] = closed
            if len(rows) < SHEET_MAX_ROWS:
                rows.append(material_row(maps, args.image_size, model.clamps))
        write_image(tmp / "sheet.png", image_grid(rows))
        write_json(tmp / "sample.json", {"model": model.name, "seeds": seeds,
                                         "truncation": args.truncation, "noise": args.noise,
                                         "tileable": args.tileable,
                                         "sheet_seeds": seeds[:SHEET_MAX_ROWS],
                                         "sheet_columns": [*MAP_NAMES, "flash render"]})
        write_json(tmp / "metrics.json", {"seams": measures,
                                          **({"seam_closed": closed_seams} if closed_seams
                                             else {})})
    if not args.quiet:
        if closed_seams:
            print(f"mgan-render sample: wrap closed over 2+ lines on {len(closed_seams)} of "
                  f"{len(seeds)} (metrics.json seam_closed)")
        print(f"mgan-render sample: {len(seeds)} materials -> {out} (sheet.png) "
              f"({time.perf_counter() - t0:.2f} s)")
    return 0


def slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation of vectors along the last axis (lerp when nearly parallel)."""
    an = a / np.linalg.norm(a, axis=-1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.clip(np.sum(an * bn, axis=-1, keepdims=True), -1.0, 1.0)
    omega = np.arccos(dot)
    so = np.sin(omega)
    safe = np.where(so < 1e-6, 1.0, so)
    out = np.where(so < 1e-6, (1 - t) * a + t * b,
                   (np.sin((1 - t) * omega) / safe) * a + (np.sin(t * omega) / safe) * b)
    return out.astype(np.float32)


def morph_command(args) -> int:
    t0 = time.perf_counter()
    if args.steps < 2:
        raise MganError(f"--steps must be >= 2, found {args.steps}")
    model = load_model(args.model)
    mode = _target(args, "morph", args.a, args.b)
    video_rel, video_abs = video_target(Path(args.out), args.video) if args.video else \
        (None, None)
    a, b = load_latent(args.a), load_latent(args.b)
    model.check_latent(a, args.a)
    model.check_latent(b, args.b)
    if is_wrapped(a) != is_wrapped(b):
        raise MganError(f"{args.a if is_wrapped(a) else args.b} was made with circular padding "
                        f"(--tileable) and the other latent was not: morph two of a kind")
    use_z = "z" in a.extra and "z" in b.extra
    ma, mb = model.decode_latent(a), model.decode_latent(b)
    frames, rows_latent, rows_naive = [], [], []
    for t in np.linspace(0.0, 1.0, args.steps):
        if use_z:
            psi = (1 - t) * float(a.extra.get("truncation", 1.0)) + \
                t * float(b.extra.get("truncation", 1.0))
            w_plus = model.w_plus_from_z(slerp(a.extra["z"], b.extra["z"], t), psi)
        else:
            w_plus = (1 - t) * a.w_plus + t * b.w_plus
        noise = [(1 - t) * x + t * y for x, y in zip(a.noise, b.noise)]
        maps = _synthesis(model, w_plus, noise, is_wrapped(a))[0]
        naive = (1 - t) * ma + t * mb
        row = material_row(maps, args.image_size, model.clamps)
        rows_latent.append(row)
        rows_naive.append(material_row(naive, args.image_size, model.clamps))
        frames.append(image_grid([row, rows_naive[-1]], pad=2))
    out = Path(args.out)
    with staged_output(out, "mgan-render morph", mode) as tmp:
        for i, f in enumerate(frames):
            write_image(tmp / "frames" / f"{i:03d}.png", f)
        # strip: renders of the latent path above renders of the naive per-pixel path
        write_image(tmp / "strip.png", image_grid([[r[4] for r in rows_latent],
                                                   [r[4] for r in rows_naive]]))
        written = ""
        if args.video:
            def held():                                  # 3 video frames per step
                for f in frames:
                    yield from (f, f, f)
            got = write_video_file(tmp / video_rel if video_rel else video_abs, held)
            written = f", {out / got.relative_to(tmp) if video_rel else got}"
        write_json(tmp / "morph.json", {"a": str(args.a), "b": str(args.b),
                                        "steps": args.steps,
                                        "space": "z (slerp)" if use_z else "W+ and noise (lerp)",
                                        "strip_rows": ["latent interpolation",
                                                       "naive per-pixel"]})
    if not args.quiet:
        print(f"mgan-render morph: {args.steps} steps in {'z' if use_z else 'W+'} -> {out} "
              f"(strip.png{written}) ({time.perf_counter() - t0:.2f} s)")
    return 0


def vary_command(args) -> int:
    t0 = time.perf_counter()
    model = load_model(args.model)
    lat = load_latent(args.latent)
    single_material(lat, args.latent)
    model.check_latent(lat, args.latent)
    seeds = _seeds(args.seeds)
    split = model.num_ws // 2 if args.split is None else args.split
    if not 0 < split < model.num_ws:
        raise MganError(f"--split must be in 1..{model.num_ws - 1}, found {split}")
    mode = _target(args, "vary", args.latent)
    base_maps = model.decode_latent(lat)
    rows = [material_row(base_maps, args.image_size, model.clamps)]
    out = Path(args.out)
    with staged_output(out, "mgan-render vary", mode) as tmp:
        for seed in seeds:          # one material in memory at a time, written as it comes
            w_plus = lat.w_plus.copy()
            noise = [n.copy() for n in lat.noise]
            if args.mode == "noise":
                noise = model.random_noise(np.random.default_rng([seed, 1]))
            else:
                other = model.w_plus_from_z(_sample_z(model, seed))
                rows_new = slice(split, None) if args.keep == "coarse" else slice(0, split)
                w_plus[:, rows_new] = other[:, rows_new]
            maps, closed = _synthesis(model, w_plus, noise, is_wrapped(lat))
            _save_material(tmp / f"seed{seed:04d}",
                           _latent_for(model, w_plus, noise, maps=maps, seed=seed,
                                       wrapped=is_wrapped(lat), closed=closed),
                           maps, model.clamps, closed)
            if len(rows) <= SHEET_MAX_ROWS:
                rows.append(material_row(maps, args.image_size, model.clamps))
        write_image(tmp / "sheet.png", image_grid(rows))
        write_json(tmp / "vary.json", {"latent": str(args.latent), "seeds": seeds,
                                       "mode": args.mode, "keep": args.keep, "split": split,
                                       "sheet_rows": ["original"] + [
                                           f"seed {s}" for s in seeds[:SHEET_MAX_ROWS]]})
    if not args.quiet:
        print(f"mgan-render vary: {len(seeds)} variations ({args.mode}, keep {args.keep}) -> "
              f"{out} (sheet.png) ({time.perf_counter() - t0:.2f} s)")
    return 0


def refine_command(args) -> int:
    # scipy (L-BFGS-B) takes ~0.7 s to import: only where refine runs, not at mgan-render's start
    from .refine import RefineConfig, refine_maps
    t0 = time.perf_counter()
    cap_dir = Path(args.capture)
    cap_dir = cap_dir.parent if cap_dir.is_file() else cap_dir
    if cap_dir.resolve() == Path(args.out).resolve():
        raise MganError("--out must not be the --capture folder (its photos would be "
                        "overwritten)")
    mode = _target(args, "refine", args.latent, cap_dir)
    lat = load_latent(args.latent)
    single_material(lat, args.latent)
    model = load_model(args.model, required=lat.maps is None)
    clamps = latent_clamps(lat, model)
    maps = latent_maps(lat, model, args.latent)[0]
    cap = load_capture(args.capture, maps.shape[-1])
    hold_idx = parse_index_list(args.holdout, "--holdout") if args.holdout else []
    fit_idx = parse_index_list(args.views, "--views") if args.views else \
        [i for i in range(cap.num_views) if i not in hold_idx]
    if set(fit_idx) & set(hold_idx):
        raise MganError(f"views {sorted(set(fit_idx) & set(hold_idx))} are both fitted and "
                        f"held out")
    if not fit_idx:
        raise MganError("no view left to fit")
    fit = cap.select(fit_idx)
    hold = cap.select(hold_idx) if hold_idx else None
    if args.iters < 1:
        raise MganError(f"--iters must be >= 1, found {args.iters}")
    bar = progress_bar(args.iters, "refine", quiet=args.quiet)

    def progress(it, loss):
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.5f}", refresh=False)

    try:
        result = refine_maps(maps, fit, holdout=hold, callback=progress,
                             config=RefineConfig(iterations=args.iters,
                                                 prior_weight=args.prior_weight,
                                                 clamps=clamps))
    finally:
        bar.close()
    out = Path(args.out)
    with staged_output(out, "mgan-render refine", mode) as tmp:
        _write_refined(tmp, args, lat, cap, result, clamps, fit_idx, hold_idx, hold)
    if not args.quiet:
        line = (f"mgan-render refine: {result.iterations} iterations, fitted-view RMSE "
                f"{result.fit_rmse_before:.4f} -> {result.fit_rmse_after:.4f}")
        if hold:
            line += (f", held-out RMSE {result.holdout_rmse_before:.4f} -> "
                     f"{result.holdout_rmse_after:.4f}")
        print(f"{line} -> {out} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _write_refined(out: Path, args, lat, cap, result, clamps, fit_idx, hold_idx, hold) -> None:
    save_maps(out / "maps", result.maps, clamps=clamps)
    save_maps(out / "maps16", result.maps, bits=16, clamps=clamps)
    refined = Latent(lat.w_plus, lat.noise, model=lat.model, model_sha256=lat.model_sha256,
                     maps=result.maps[None], loss=result.loss_history[-1]
                     if result.loss_history else None, camera_pos=cap.camera_pos,
                     light_pos=cap.light_pos, light_power=cap.light_power,
                     image_size=cap.image_size,
                     extra={**lat.extra, **clamps_extra(clamps), "refined": np.array(True)})
    save_latent(out / "latent.npz", refined)
    renders = render_flash(result.maps, cap.camera_pos, cap.light_pos, cap.light_power,
                           cap.image_size, clamps=clamps)
    for name, img in zip(cap.names, renders):
        write_image(out / f"{name}.png", img)
    write_image(out / "compare.png", image_grid([list(cap.images), list(renders)]))
    report = {
        "latent": str(args.latent), "capture": str(args.capture), "fit_views": fit_idx,
        "holdout_views": hold_idx, "iterations": result.iterations,
        "prior_weight": args.prior_weight, "message": result.message,
        "seconds": result.seconds,
        "fit_rmse": {"before": result.fit_rmse_before, "after": result.fit_rmse_after},
        "holdout_rmse": {"before": result.holdout_rmse_before,
                         "after": result.holdout_rmse_after} if hold else None,
        "loss_history": result.loss_history,
        "after": view_metrics(cap.images, renders, cap.names),
        "seams": seam_scores(clamp(result.maps, clamps)),
    }
    write_json(out / "report.json", report)


COMMANDS = {"sample": sample_command, "morph": morph_command, "vary": vary_command,
            "refine": refine_command}
