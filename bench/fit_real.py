"""Held-out error on real flash captures: the default ``mgan-fit`` pipeline against per-pixel
fitting and against the authors' own maps, with the prior's capacity for each; prints JSON and
writes a Markdown table.

    python bench/fit_real.py [--captures all|quick|NAME,...] [--methods gan,none,authors,embed]
                             [--jobs 2] [--out DIR] [--results DIR] [--iters N]
                             [--embed-iters 300] [--model PATH] [--redo] [--stored]
                             [-- EXTRA mgan-fit FLAGS]

Every real capture under ``../shared/data/captures`` (``real38/<name>``, ``yellow_box``,
``bath_tile``; research use only: nothing of them is written into the repository, the outputs
go to ``--out``, default ``out/fit_real``) is run as a user runs it, one thread per process and
``--jobs`` processes at once:

* ``gan``: ``mgan-fit CAPTURE --views 0-6 --holdout 7,8`` (the default pipeline);
* ``none``: the same with ``--prior none`` (the per-pixel baseline);
* ``authors``: where the capture has the authors' fitted maps (``authors_maps_1024.jpg``), those
  maps at 256 px rendered at the same views against the same photos, read as ``mgan-fit`` reads
  them (no process; the authors fitted all nine views, so they saw the held-out ones);
* ``embed``: the capacity diagnostic, ``mgan-fit --embed AUTHORS_MAPS`` (W, then W+, then W+
  and noise), its W+N maps rendered at all nine views: if even the embedding of the authors'
  maps is far from the photos, the gap is the prior's capacity, not the fit.

Held-out RMSE is the mean over views 7-8 of the gamma-space RMSE of ``report.json`` (the
toolkit's renderer, which equals the authors' to 4e-5); SSIM is its mean SSIM (same views,
gamma space, no learned weights). ``cpu_s`` is the user+system CPU time of the process.
Resumable: a finished (capture, method) keeps its figures in
``RESULTS/<capture>/<method>-<hash of its key>.json`` (``--results``, default
``bench/results/fit_real``: numbers only, small, kept in the repository so that the table grows
across machines) and is not run again unless ``--redo``. The key: :data:`RESULTS_VERSION`, the
command without its output folder and model path, the capture named relative to the captures
folder, and the SHA-256 of the model file (so a new default model, or a variant's flags, are
measured afresh and never replace another key's figures). A failed fit is not kept. The fits
themselves (maps, renders, logs) stay under ``--out``. ``quick`` is the representative subset
of :data:`QUICK` for A/B runs.

The table (``RESULTS/table.md``, for the captures of the run): per capture the held-out RMSEs,
the ratios gan/authors and gan/none, the embedding's and the authors' RMSE at all nine views,
and the geometric means over the captures that have each value. The CPU model and ISA are
printed with the results.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_CAPTURES = REPO.parent / "shared" / "data" / "captures"
sys.path.insert(0, str(REPO))

AUTHORS_MAPS = "authors_maps_1024.jpg"
# part of every result's key: raise it when a change of mgan-fit's defaults changes what a
# (capture, method) measures, so that the stored figures are measured again
RESULTS_VERSION = 1
FIT_VIEWS, HOLDOUT = "0-6", "7,8"
METHODS = ("gan", "none", "authors", "embed")
# the quick A/B subset: one capture per kind of material of the 29 (wood grain, shiny stone,
# matte tile, leather, plastic, plaster, printed card, fabric-like bag) and the two real
# captures of the project's own phone
QUICK = ("wood-knotty", "stone-spec-granite", "stone-smalltile", "leather-brown",
         "plastic-red-carton", "wall-plaster-white", "giftbag1", "yellow_box", "bath_tile")


def find_captures(root: Path = SHARED_CAPTURES) -> dict[str, Path]:
    """Every capture folder under ``root`` (one level of grouping folders), by name."""
    from mgan_training.fit.inputs import is_capture
    found: dict[str, Path] = {}
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if not p.is_dir():
            continue
        if is_capture(p):
            found[p.name] = p
        else:
            found.update({q.name: q for q in sorted(p.iterdir()) if q.is_dir() and is_capture(q)})
    return found


def _run(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """Run ``cmd`` with its output to ``log``: (exit status, wall s, CPU s of the child)."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, "OMP_NUM_THREADS": "1"})
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, time.perf_counter() - t0, usage.ru_utime + usage.ru_stime


def _capture(capture: Path):
    """The photos as mgan-fit reads them at the working resolution."""
    from mgan_runtime.capture import load_capture
    return load_capture(capture, 256)


def _evaluate(maps, cap) -> dict:
    """Held-out, fitted and all-view metrics of maps at a capture's views (a ``Capture`` of
    :func:`_capture`), as mgan-fit has them; every view rendered once."""
    from mgan_runtime.preview import view_metrics
    from mgan_training.fit import FitOptions
    from mgan_training.fit.inputs import select_views
    from mgan_training.fit.outputs import evaluate
    fit, hold = select_views(len(cap.names), FIT_VIEWS, HOLDOUT, "capture")
    renders, m = evaluate(maps, cap, fit, hold, FitOptions().clamps)
    every = view_metrics(cap.images, renders, list(cap.names))
    return {"heldout_rmse": m["holdout"]["mean_rmse"], "heldout_ssim": m["holdout"]["mean_ssim"],
            "fitted_rmse": m["fitted"]["mean_rmse"], "all_rmse": every["mean_rmse"]}


def swap_diagnostic(capture: Path, folder: Path, cap=None) -> dict:
    """Which map the prior cannot reproduce: the all-view RMSE of the W+N embedding with one
    map (albedo, normal, roughness, specular) replaced by the authors' own."""
    from mgan_runtime.latent import load_latent
    from mgan_runtime.mapio import load_maps
    from mgan_runtime.maps import ALBEDO, NORMAL, ROUGHNESS, SPECULAR
    cap = _capture(capture) if cap is None else cap
    lat = next((folder / "run").glob("*/latent.npz"))
    emb = np.asarray(load_latent(lat).maps, np.float32).reshape(9, 256, 256)
    authors = load_maps(capture / AUTHORS_MAPS, 256)
    out = {}
    for name, sl in (("albedo", ALBEDO), ("normal", NORMAL), ("roughness", ROUGHNESS),
                     ("specular", SPECULAR)):
        mixed = emb.copy()
        mixed[sl] = authors[sl]
        out[name] = _evaluate(mixed, cap)["all_rmse"]
    return out


def iterations_of(method: str, iters: int | None) -> int:
    """``--iters`` of a fit method: the given count, else mgan-fit's default for it."""
    from mgan_training.fit import LATENT_ITERATIONS, PIXEL_ITERATIONS
    if iters is not None:
        return iters
    return PIXEL_ITERATIONS if method == "none" else LATENT_ITERATIONS


def fit_cmd(capture: Path, method: str, out: Path, args, extra) -> list[str]:
    cmd = [sys.executable, "-m", "mgan_training.fit_cli"]
    if method == "embed":
        cmd += ["--embed", str(capture / AUTHORS_MAPS), "--embed-iters", str(args.embed_iters)]
    else:
        cmd += [str(capture), "--views", FIT_VIEWS, "--holdout", HOLDOUT,
                "--iters", str(iterations_of(method, args.iters))]
        cmd += ["--prior", "none"] if method == "none" else []
    cmd += ["--out", str(out), "--threads", "1", "-q", "--force"]
    cmd += ["--model", args.model] if args.model else []
    return cmd + (list(extra) if method != "embed" else [])


def model_sha256(model: str | None) -> str:
    """SHA-256 of the model file that mgan-fit resolves ``--model`` to (the default model when
    None)."""
    from mgan_training.fit.inputs import resolve_model_path
    h = hashlib.sha256()
    with open(resolve_model_path(model), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _model_of(cmd: list[str]) -> str | None:
    """The ``--model`` that ``cmd`` passes to mgan-fit (the last one, as argparse takes it)."""
    at = [i for i, w in enumerate(cmd) if w == "--model"]
    return cmd[at[-1] + 1] if at else None


def portable_command(capture: Path, cmd: list[str]) -> list[str]:
    """``cmd`` less its interpreter, output folder and model path, with the capture named
    relative to the captures folder: the same words on every machine."""
    rel = capture.relative_to(SHARED_CAPTURES) if capture.is_relative_to(SHARED_CAPTURES) \
        else capture
    words, skip = [], False
    for w in cmd[1:]:
        if skip:
            skip = False
        elif w in ("--out", "--model"):
            skip = True
        else:
            words.append(f"captures/{rel}" if w == str(capture) else
                         f"captures/{rel}/{AUTHORS_MAPS}" if w == str(capture / AUTHORS_MAPS)
                         else w)
    return words


def result_key(capture: Path, cmd: list[str] | None, model_digest: str | None) -> str:
    """What a stored result was measured with: :data:`RESULTS_VERSION`, the portable command
    and the SHA-256 of the model file (none for ``--prior none``, which uses no model; the
    authors' maps: the capture only)."""
    if cmd is None:
        return "authors " + portable_command(capture, ["", str(capture)])[0]
    model = f" model-file-sha256={model_digest}" if model_digest else ""
    return f"v{RESULTS_VERSION} " + " ".join(portable_command(capture, cmd)) + model


def result_path(results: Path, capture: Path, method: str, key: str) -> Path:
    """Where the result of ``key`` is kept: one file per key, so that a variant (other flags,
    another model) never replaces the default pipeline's figures."""
    return Path(results) / capture.name / f"{method}-{hashlib.sha256(key.encode()).hexdigest()[:10]}.json"


def run_one(capture: Path, method: str, args, extra) -> dict:
    """One (capture, method): its result dict, read back from RESULTS when already done."""
    folder = Path(args.out) / capture.name / method
    has_authors = (capture / AUTHORS_MAPS).is_file()
    if method in ("authors", "embed") and not has_authors:
        return {"skipped": f"no {AUTHORS_MAPS}"}
    cmd = None if method == "authors" else fit_cmd(capture, method, folder / "run", args, extra)
    digest = model_sha256(_model_of(cmd)) if cmd is not None and method != "none" else None
    key = result_key(capture, cmd, digest)
    done = result_path(args.results, capture, method, key)
    if done.is_file() and not args.redo:
        old = json.loads(done.read_text())
        if old.get("key") == key:
            return old
    if getattr(args, "stored", False):
        return {"skipped": "not measured yet"}
    folder.mkdir(parents=True, exist_ok=True)
    done.parent.mkdir(parents=True, exist_ok=True)
    from mgan_runtime.latent import load_latent
    from mgan_runtime.mapio import load_maps
    if method == "authors":
        t0 = time.process_time()
        res = _evaluate(load_maps(capture / AUTHORS_MAPS, 256), _capture(capture))
        res["cpu_s"] = round(time.process_time() - t0, 1)
    else:
        code, wall, cpu = _run(cmd, folder / "log.txt")
        if code != 0:
            tail = (folder / "log.txt").read_text().strip().splitlines()[-1:]
            res = {"error": tail, "command": " ".join(cmd), "log": str(folder / "log.txt")}
            return res                      # not kept: the next run tries again
        from mgan_runtime.sysinfo import cpu_info
        c = cpu_info()
        res = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "date": time.strftime("%Y-%m-%d"),
               "cpu": " ".join(str(c.get(k, "")) for k in ("model", "family_model")).strip()
               + " (" + ", ".join(c["isa"]) + ")"}
        if method == "embed":
            rep_path = next((folder / "run").glob("*/embed.json"))
            rep = json.loads(rep_path.read_text())
            maps = load_latent(rep_path.parent / "latent.npz").maps[0]   # W+N, not 8-bit PNGs
            cap = _capture(capture)
            res.update(_evaluate(maps, cap), map_rmse=rep["map_rmse"],
                       with_authors_map=swap_diagnostic(capture, folder, cap))
        else:
            rep_path = next((folder / "run").glob("*/report.json"))
            rep = json.loads(rep_path.read_text())
            m = rep["metrics"]
            res.update(heldout_rmse=m["holdout"]["mean_rmse"],
                       heldout_ssim=m["holdout"]["mean_ssim"],
                       fitted_rmse=m["fitted"]["mean_rmse"],
                       seam=(rep.get("seams") or {}).get("max"),
                       stages=[s.get("stage") for s in rep.get("stages", [])],
                       features=(rep.get("features") or {}).get("kind"))
            lat = rep.get("metrics_latent", {}).get("holdout", {}).get("mean_rmse")
            if lat is not None:
                res["latent_heldout_rmse"] = lat
        res["command"] = "mgan-fit " + " ".join(portable_command(capture, cmd)[2:])
    done.write_text(json.dumps({"key": key, **res}, indent=1))
    return {"key": key, **res}


def geomean(values) -> float | None:
    v = [x for x in values if x is not None and x > 0]
    return math.exp(sum(math.log(x) for x in v) / len(v)) if v else None


def summarize(rows: list[dict]) -> dict:
    """Per-capture ratios and the geometric means (over the captures with each value)."""
    def val(r, method, key="heldout_rmse"):
        return (r.get(method) or {}).get(key)

    for r in rows:
        g, n, a = val(r, "gan"), val(r, "none"), val(r, "authors")
        r["gan_over_authors"] = g / a if g and a else None
        r["gan_over_none"] = g / n if g and n else None
        e, a9 = val(r, "embed", "all_rmse"), val(r, "authors", "all_rmse")
        r["embed_over_authors_all_views"] = e / a9 if e and a9 else None
        swap = (r.get("embed") or {}).get("with_authors_map") or {}
        r["embed_with_authors_map_over_authors"] = {k: v / a9 for k, v in swap.items()} \
            if a9 else {}
    with_authors = [r for r in rows if val(r, "authors") is not None]
    return {
        "captures": len(rows),
        "with_authors_maps": len(with_authors),
        "geomean_gan_over_authors": geomean(r["gan_over_authors"] for r in with_authors),
        "geomean_gan_over_none": geomean(r["gan_over_none"] for r in with_authors),
        "geomean_gan_over_none_all": geomean(r["gan_over_none"] for r in rows),
        "geomean_embed_over_authors_all_views": geomean(
            r["embed_over_authors_all_views"] for r in with_authors),
        # the same with one map of the embedding replaced by the authors' (which map it lacks)
        "geomean_embed_with_authors_map_over_authors": {
            k: geomean(r["embed_with_authors_map_over_authors"].get(k) for r in with_authors)
            for k in ("albedo", "normal", "roughness", "specular")},
        "geomean_heldout": {m: geomean(val(r, m) for r in with_authors) for m in METHODS[:3]},
        "complete": {m: sum(val(r, m) is not None for r in rows) for m in METHODS},
        "max_gan_cpu_s": max((val(r, "gan", "cpu_s") or 0 for r in rows), default=0),
    }


def table(rows: list[dict], summary: dict) -> str:
    def f(x, d=4):
        return "-" if x is None else f"{x:.{d}f}"

    def v(r, m, k="heldout_rmse"):
        return (r.get(m) or {}).get(k)

    head = ("| capture | authors' maps | gan | none | gan / authors | gan / none | "
            "embedding, 9 views | the same, authors' normal | authors', 9 views | gan SSIM | "
            "gan CPU s |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = [f"| {r['capture']} | {f(v(r, 'authors'))} | {f(v(r, 'gan'))} | {f(v(r, 'none'))} | "
             f"{f(r['gan_over_authors'], 2)} | {f(r['gan_over_none'], 2)} | "
             f"{f(v(r, 'embed', 'all_rmse'))} | "
             f"{f(((r.get('embed') or {}).get('with_authors_map') or {}).get('normal'))} | "
             f"{f(v(r, 'authors', 'all_rmse'))} | "
             f"{f(v(r, 'gan', 'heldout_ssim'), 3)} | {f(v(r, 'gan', 'cpu_s'), 0)} |" for r in rows]
    s = summary
    g = s["geomean_heldout"]
    lines.append(f"| **geometric mean** ({s['with_authors_maps']} with the authors' maps) | "
                 f"{f(g['authors'])} | {f(g['gan'])} | {f(g['none'])} | "
                 f"**{f(s['geomean_gan_over_authors'], 2)}** | "
                 f"**{f(s['geomean_gan_over_none'], 2)}** | "
                 f"embedding / authors' {f(s['geomean_embed_over_authors_all_views'], 2)} | "
                 f"{f(s['geomean_embed_with_authors_map_over_authors']['normal'], 2)} | | | |")
    return head + "\n".join(lines) + "\n"


def split_extra(argv) -> tuple[list[str], list[str]]:
    """The script's own arguments and the mgan-fit flags after ``--``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        return argv, []
    k = argv.index("--")
    return argv[:k], argv[k + 1:]


def capture_names(spec: str, found: dict) -> tuple[list[str], list[str]]:
    """The captures of ``--captures`` (all, quick or names) and those of them not found."""
    names = (list(found) if spec == "all" else list(QUICK) if spec == "quick"
             else spec.split(","))
    return names, [n for n in names if n not in found]


def main(argv=None) -> int:
    argv, extra = split_extra(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--captures", default="all", help="all, quick, or names (comma-separated)")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 1)))
    p.add_argument("--out", default=str(REPO / "out" / "fit_real"),
                   help="the fits' folders (maps, renders, logs)")
    p.add_argument("--results", default=str(REPO / "bench" / "results" / "fit_real"),
                   help="the figures of each (capture, method) and table.md")
    p.add_argument("--iters", type=int, default=None,
                   help="mgan-fit --iters (default: mgan-fit's own, 300 for gan, 2000 for none; "
                   "always passed, so that a stored result says what it ran)")
    p.add_argument("--embed-iters", type=int, default=300)
    p.add_argument("--model", help="mgan-fit --model (default: the default model)")
    p.add_argument("--redo", action="store_true", help="run again what RESULTS already has")
    p.add_argument("--stored", action="store_true", help="run nothing: the table of what RESULTS "
                   "has for these captures and methods")
    args = p.parse_args(argv)
    from mgan_runtime.sysinfo import cpu_info

    found = find_captures()
    if not found:
        print(f"fit_real: no captures under {SHARED_CAPTURES}", file=sys.stderr)
        return 1
    names, missing = capture_names(args.captures, found)
    if missing:
        print(f"fit_real: not found under {SHARED_CAPTURES}: {', '.join(missing)}", file=sys.stderr)
        return 1
    methods = [m for m in args.methods.split(",") if m]
    bad = sorted(set(methods) - set(METHODS))
    if bad:
        print(f"fit_real: unknown method(s) {', '.join(bad)}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    rows = {n: {"capture": n} for n in names}
    # the slow fits first, so that the parallel processes end together
    order = sorted(((n, m) for n in names for m in methods),
                   key=lambda nm: ("gan", "none", "embed", "authors").index(nm[1]))

    def one(nm):
        n, m = nm
        res = run_one(found[n], m, args, extra)
        print(json.dumps({"capture": n, m: {k: res.get(k) for k in (
            "heldout_rmse", "all_rmse", "cpu_s", "error", "skipped") if k in res}}),
            file=sys.stderr, flush=True)
        return n, m, res

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for n, m, res in pool.map(one, order):
            rows[n][m] = res
    rows_list = [rows[n] for n in names]
    summary = summarize(rows_list)
    md = table(rows_list, summary)
    Path(args.results).mkdir(parents=True, exist_ok=True)
    (Path(args.results) / "table.md").write_text(md)
    print(md, file=sys.stderr)
    print(json.dumps({"benchmark": "fit_real", "cpu": cpu_info(), "jobs": args.jobs,
                      "threads_per_job": 1,
                      "iters": {m: iterations_of(m, args.iters) for m in methods
                                if m in ("gan", "none")},
                      "extra_flags": extra,
                      "model": args.model or "default",
                      "wall_s": round(time.perf_counter() - t0),
                      "loadavg": os.getloadavg(), "summary": summary, "results": rows_list},
                     indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
