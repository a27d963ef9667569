"""How early the latent fit can choose between its two starts; prints JSON.

    python bench/start_choice.py [--model CKPT] [--iters 80] [--at 10,20,40,60,80] [--threads N]

``mgan-fit`` fits the paper's two starts (the mean latent and the low-roughness one) side by side
for ``--select-iters`` iterations, keeps the one whose pixel MSE, averaged over the last
``select_window`` (20) iterations, is lower, and goes on with it alone. On a CPU the two run one
after the other, so the warm-up costs those iterations twice.

This study fits each start alone for ``--iters`` iterations (on a CPU the same trajectory as in
the warm-up: the two rows do not interact) on the captures of ``bench/fit_quality.py`` (its
first ``--procedural`` procedural materials, 8 of its 11 by default, and the held-out CC0
materials, rendered at the yellow_box geometry), the
bundled example and the real captures of ``../shared`` (views 0-6), and reports for each
warm-up length of ``--at`` the start chosen by ``mgan-fit``'s rule on the first k iterations,
whether it agrees with the choice at ``--iters``, and its regret: how much higher the chosen
start's smoothed pixel MSE at ``--iters`` is than the best one's (0 where they agree). Each row
also has the starts' smoothed pixel MSE at every ``--at`` length (``scores_at``: how far apart
they were when the choice was made). ``--skip``/``--limit`` run a share of the captures, for
running shares side by side.

Default model, and whatever feature loss the machine has (the weight-free fallback without a
VGG-19 file). The CPU model and ISA are printed with the results.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from fit_quality import (  # noqa: E402
    FIT_VIEWS,
    SHARED,
    heldout_library,
    materials,
    render_capture,
    yellow_box_geometry,
)

from mgan_runtime.capture import load_capture  # noqa: E402
from mgan_runtime.sysinfo import cpu_info, retain_freed_memory  # noqa: E402
from mgan_training import fit as fitting  # noqa: E402
from mgan_training.fit.optim import choose_start  # noqa: E402
from mgan_training.vgg import load_feature_extractor  # noqa: E402


def captures(res: int, n_procedural: int) -> list[tuple[str, object]]:
    out = []
    if (SHARED / "captures" / "yellow_box").is_dir():
        geo = yellow_box_geometry()
        for name, gt in materials(res, n_procedural, heldout_library()):
            out.append((name, render_capture(gt, geo)))
    out.append(("example/metalplates006", load_capture(REPO / "examples" / "metalplates006", res)))
    for name in ("yellow_box", "bath_tile"):
        if (SHARED / "captures" / name).is_dir():
            out.append((f"real/{name}", load_capture(SHARED / "captures" / name, res)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="checkpoint (default: the default model)")
    p.add_argument("--iters", type=int, default=80, help="iterations of each start")
    p.add_argument("--at", default="10,20,40,60,80", help="warm-up lengths to evaluate")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--procedural", type=int, default=8,
                   help="procedural materials of bench/fit_quality.py (one per family in turn)")
    p.add_argument("--limit", type=int, default=0, help="first N captures only (0: all)")
    p.add_argument("--skip", type=int, default=0,
                   help="leave out the first N captures (with --limit: run a share of them)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    allocator = retain_freed_memory()
    at = sorted({int(k) for k in args.at.split(",") if k} | {args.iters})
    if at[0] < 1 or at[-1] > args.iters:
        print(f"start_choice: --at must lie in 1..{args.iters}", file=sys.stderr)
        return 2
    from mgan_training.checkpoint import generator_from_checkpoint, load_checkpoint
    from mgan_training.fit_cli import resolve_model_path
    model_path = resolve_model_path(args.model)
    ckpt = load_checkpoint(model_path)
    G = generator_from_checkpoint(ckpt, source=str(model_path)).eval().requires_grad_(False)
    extractor = load_feature_extractor(None)
    starts = fitting.initial_latents(G, ckpt.get("latents"), seed=0)
    base = fitting.FitConfig()
    cfg = fitting.FitConfig(iterations=args.iters, select_iterations=args.iters, precision="fp32")
    rows = []
    caps = captures(G.config.resolution, args.procedural)
    caps = caps[args.skip:]
    if args.limit:
        caps = caps[:args.limit]
    t0 = time.perf_counter()
    for name, cap in caps:
        views = fitting.Views.from_capture(cap.select(FIT_VIEWS))
        hist = {}
        for start, code in starts.items():
            r = fitting.fit_latent(G, views, cfg, extractor, {start: code})
            hist[start] = list(r.history["pixel"])
        final, final_scores = choose_start(hist, base.select_window)
        best = min(final_scores.values())
        row = {"capture": name, "chosen_at": {}, "agrees": {}, "regret": {},
               "smoothed_pixel_mse": final_scores, "scores_at": {}}
        for k in at:
            chosen, scores = choose_start({s: h[:k] for s, h in hist.items()},
                                          min(base.select_window, k))
            row["scores_at"][k] = scores
            row["chosen_at"][k] = chosen
            row["agrees"][k] = chosen == final
            row["regret"][k] = final_scores[chosen] / best - 1.0
        rows.append(row)
        print(json.dumps({"capture": name, "chosen_at": row["chosen_at"],
                          "regret": {k: round(v, 4) for k, v in row["regret"].items()}}),
              file=sys.stderr, flush=True)
    summary = {k: {"agreement": sum(r["agrees"][k] for r in rows) / max(1, len(rows)),
                   "max_regret": max((r["regret"][k] for r in rows), default=0.0),
                   "mean_regret": sum(r["regret"][k] for r in rows) / max(1, len(rows))}
               for k in at}
    print(json.dumps({
        "benchmark": "start_choice",
        "setup": {"model": str(model_path), "iters": args.iters, "window": base.select_window,
                  "features": getattr(extractor, "kind", type(extractor).__name__),
                  "views": FIT_VIEWS, "captures": len(rows)},
        "machine": {"cpu": cpu_info(), "threads": torch.get_num_threads(), "allocator": allocator,
                    "torch": torch.__version__},
        "summary": summary, "rows": rows, "seconds": round(time.perf_counter() - t0, 1)},
        indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
