#!/usr/bin/env bash
# Quickstart: install, then run the main job on the bundled example: mgan-fit with the default
# model (models/default/), fitting views 0-6 of examples/metalplates006 and evaluating 7-8.
#   ITERS (default mgan-fit's: 300 latent iterations; the paper's 2000), REFINE (refinement iterations,
#   default mgan-fit's: 300), THREADS (default: the free cores),
#   BUDGET (default 300: seconds the whole script may take once installed),
#   FEATURE_VIEWS (mgan-fit --feature-views K; 0: VGG-19 features of every view, the paper's
#   loss). Unset, and with a VGG-19 file found (MGAN_VGG or torch hub's cache), the script
#   measures on this machine what the VGG-19 loss would cost and takes the richest loss whose
#   predicted time fits BUDGET: every view, 2 or 1 views per iteration, or else the weight-free
#   loss (python -m mgan_training.loss_budget; it prints what it chose and why). Without a VGG
#   file, or with MGAN_VGG=none, the fit uses the weight-free loss.
set -euo pipefail
cd "$(dirname "$0")/.."
started=$(date +%s)
scripts/setup.sh
if [ -z "${FEATURE_VIEWS+set}" ]; then
  VGG=$(.venv/bin/python -c "
import sys
from mgan_runtime.errors import ModelError
from mgan_training.vgg import find_vgg_weights
try:
    found = find_vgg_weights()
except ModelError as e:   # MGAN_VGG names a missing file
    sys.exit(f'quickstart: {e}')
print(found or '')")
  if [ -n "$VGG" ]; then
    echo "quickstart: VGG-19 weights found ($VGG); measuring what its loss costs here"
    budget=$(( ${BUDGET:-300} - ($(date +%s) - started) - 10 ))   # 10 s for the outputs' margin
    choice=$(.venv/bin/python -m mgan_training.loss_budget examples/metalplates006 --views 0-6 \
        ${ITERS:+--iters "$ITERS"} ${REFINE:+--refine "$REFINE"} ${THREADS:+--threads "$THREADS"} \
        --budget "$budget")
    case "$choice" in
      "vgg "*) FEATURE_VIEWS="${choice#vgg }" ;;
      *) export MGAN_VGG=none ;;
    esac
  fi
fi
.venv/bin/mgan-fit examples/metalplates006 --views 0-6 --holdout 7,8 \
    ${ITERS:+--iters "$ITERS"} ${REFINE:+--refine "$REFINE"} ${THREADS:+--threads "$THREADS"} ${FEATURE_VIEWS:+--feature-views "$FEATURE_VIEWS"} \
    --out out/quickstart --force
echo "results: out/quickstart/metalplates006 (index.html, summary.png, report.json, maps/, renders/, latent.npz) in $(( $(date +%s) - started )) s"
