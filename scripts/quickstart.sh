#!/usr/bin/env bash
# Quickstart: install, then run the main job on the bundled example: mgan-fit with the default
# model (models/default/), fitting views 0-6 of examples/metalplates006 and evaluating 7-8.
#   ITERS (default 500; the paper's 2000 is mgan-fit's default), REFINE (refinement iterations,
#   default mgan-fit's: 300),
#   THREADS (default: all cores), FEATURE_VIEWS (mgan-fit --feature-views: with VGG-19 weights
#   present, 3 runs the quickstart in under 5 minutes on 2 cores of an AMX Xeon instead of 5-6;
#   on an AVX2-only CPU the exact VGG loss takes about 35 minutes there, README "On an AVX2-only CPU")
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/mgan-fit examples/metalplates006 --views 0-6 --holdout 7,8 \
    --iters "${ITERS:-500}" ${REFINE:+--refine "$REFINE"} ${THREADS:+--threads "$THREADS"} ${FEATURE_VIEWS:+--feature-views "$FEATURE_VIEWS"} \
    --out out/quickstart --force
echo "results: out/quickstart/metalplates006 (summary.png, report.json, maps/, renders/, latent.npz)"
