"""Fitting with several models and keeping, per capture, the fit that renders its own fitted
views best: what it would give on the real-capture benchmark, from the results that
``bench/fit_real.py`` stored for each model (it fits nothing; run fit_real with ``--model M``
for each model first). Prints JSON and a Markdown table.

    python bench/select_models.py --models DEFAULT,OTHER[,...] [--captures all|quick|NAMES]
                                  [--results DIR] [--iters N] [-- EXTRA mgan-fit FLAGS]

``DEFAULT`` is ``default`` for the default model or a model file, as ``fit_real.py --model``
takes it; the first model is the baseline of the ratios. The choice reads only the fitted
views' RMSE (``fitted_rmse``), never the held-out views, so it is one a user's run could make;
its CPU time is the sum of the models' fits. A capture that lacks a result for any of the
models is left out, and named.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fit_real  # noqa: E402


def stored(capture: Path, model: str, args, extra) -> dict | None:
    """The stored ``gan`` result of ``capture`` fitted with ``model`` (None: not measured)."""
    ns = argparse.Namespace(out=str(args.out), results=args.results, iters=args.iters,
                            model=None if model == "default" else model, redo=False,
                            stored=True, embed_iters=300)
    res = fit_real.run_one(capture, "gan", ns, extra)
    return res if "heldout_rmse" in res else None


def choose(results: dict[str, dict]) -> str:
    """The model whose fit renders its fitted views best (the first on a tie)."""
    return min(results, key=lambda m: results[m]["fitted_rmse"])


def summarize(rows: list[dict], models: list[str]) -> dict:
    base = models[0]
    with_authors = [r for r in rows if r["authors"] is not None]
    ratio = {m: [r["heldout"][m] / r["heldout"][base] for r in rows] for m in models}
    chosen = [r["heldout"][r["chosen"]] / r["heldout"][base] for r in rows]
    return {
        "captures": len(rows),
        "with_authors_maps": len(with_authors),
        "geomean_over_first": {**{m: fit_real.geomean(ratio[m]) for m in models},
                               "chosen": fit_real.geomean(chosen)},
        "geomean_over_authors": {
            **{m: fit_real.geomean(r["heldout"][m] / r["authors"] for r in with_authors)
               for m in models},
            "chosen": fit_real.geomean(r["heldout"][r["chosen"]] / r["authors"]
                                       for r in with_authors)},
        "chosen_worse_than_first_by_5pct": [r["capture"] for r, c in zip(rows, chosen) if c > 1.05],
        "chosen_counts": {m: sum(r["chosen"] == m for r in rows) for m in models},
        "max_cpu_s_all_models": max((sum(r["cpu_s"].values()) for r in rows), default=0),
    }


def table(rows: list[dict], models: list[str], summary: dict) -> str:
    head = ("| capture | " + " | ".join(f"{m}: held-out (fitted)" for m in models)
            + " | chosen | chosen / first |\n|---" + "|---" * (len(models) + 2) + "|\n")
    lines = []
    for r in rows:
        cells = [f"{r['heldout'][m]:.4f} ({r['fitted'][m]:.4f})" for m in models]
        lines.append(f"| {r['capture']} | " + " | ".join(cells) + f" | {r['chosen']} | "
                     f"{r['heldout'][r['chosen']] / r['heldout'][models[0]]:.3f} |")
    g = summary["geomean_over_first"]
    lines.append("| **geometric mean / first** | " + " | ".join(f"{g[m]:.3f}" for m in models)
                 + f" | | **{g['chosen']:.3f}** |")
    a = summary["geomean_over_authors"]
    lines.append(f"| **/ authors' maps ({summary['with_authors_maps']})** | "
                 + " | ".join(f"{a[m]:.3f}" for m in models) + f" | | **{a['chosen']:.3f}** |")
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv, extra = fit_real.split_extra(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", required=True,
                   help="comma-separated: 'default' or model files; the first is the baseline")
    p.add_argument("--captures", default="all", help="all, quick, or names (comma-separated)")
    p.add_argument("--results", default=str(fit_real.REPO / "bench" / "results" / "fit_real"))
    p.add_argument("--out", default=str(fit_real.REPO / "out" / "fit_real"))
    p.add_argument("--iters", type=int, default=None, help="as fit_real.py --iters")
    args = p.parse_args(argv)
    models = [m for m in args.models.split(",") if m]
    if len(models) < 2:
        print("select_models: --models needs two or more", file=sys.stderr)
        return 1
    found = fit_real.find_captures()
    if not found:
        print(f"select_models: no captures under {fit_real.SHARED_CAPTURES}", file=sys.stderr)
        return 1
    names, missing = fit_real.capture_names(args.captures, found)
    if missing:
        print(f"select_models: not found: {', '.join(missing)}", file=sys.stderr)
        return 1
    rows, left_out = [], []
    for n in names:
        res = {m: stored(found[n], m, args, extra) for m in models}
        if any(v is None for v in res.values()):
            left_out.append(n)
            continue
        authors = fit_real.run_one(found[n], "authors", argparse.Namespace(
            out=args.out, results=args.results, stored=True, redo=False), extra)
        rows.append({"capture": n, "chosen": choose(res),
                     "heldout": {m: v["heldout_rmse"] for m, v in res.items()},
                     "fitted": {m: v["fitted_rmse"] for m, v in res.items()},
                     "cpu_s": {m: v.get("cpu_s") or 0.0 for m, v in res.items()},
                     "authors": authors.get("heldout_rmse")})
    if not rows:
        print("select_models: no capture has stored results for every model "
              "(run bench/fit_real.py --model M for each)", file=sys.stderr)
        return 1
    summary = summarize(rows, models)
    print(table(rows, models, summary), file=sys.stderr)
    if left_out:
        print(f"select_models: left out (a model's result is missing): {', '.join(left_out)}",
              file=sys.stderr)
    print(json.dumps({"benchmark": "select_models", "models": models, "extra_flags": extra,
                      "left_out": left_out, "summary": summary, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
