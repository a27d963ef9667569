#!/usr/bin/env bash
# Quickstart: install, then run the main job on the bundled example: mgan-fit with the default
# model (models/default/), fitting views 0-6 of examples/metalplates006 and evaluating 7-8.
#   ITERS (default 500; the paper's 2000 is mgan-fit's default), REFINE (refinement iterations,
#   default mgan-fit's: 300),
#   THREADS (default: all cores), FEATURE_VIEWS (mgan-fit --feature-views K; default: 2 when a
#   VGG-19 file is found, else unset). With VGG-19 weights the exact feature loss (FEATURE_VIEWS=0)
#   took 5:09 on 2 cores of an AMX Xeon and would take about 35 minutes on an AVX2-only CPU; the
#   feature loss of 2 views per iteration took 2:54 on that Xeon (about 12 minutes on AVX2 code
#   paths) and had held-out RMSE 1.003x the exact loss's on bench/fit_quality.py (README,
#   "--feature-views"). The fallback loss (no VGG file, or MGAN_VGG=none) always covers every
#   view.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if [ -z "${FEATURE_VIEWS+set}" ]; then
  VGG=$(.venv/bin/python -c "
import sys
from mgan_runtime.errors import ModelError
from mgan_runtime.sysinfo import cpu_has_native_bf16
from mgan_training.vgg import find_vgg_weights
try:
    found = find_vgg_weights()
except ModelError as e:   # MGAN_VGG names a missing file
    sys.exit(f'quickstart: {e}')
print(f'{found} {int(cpu_has_native_bf16())}' if found else '')")
  if [ -n "$VGG" ]; then
    FEATURE_VIEWS=2
    echo "quickstart: VGG-19 weights found (${VGG% *}): the feature loss of 2 views per iteration (FEATURE_VIEWS=0 for all 7)"
    if [ "${VGG##* }" = 0 ]; then
      echo "quickstart: this CPU has no native bf16, so VGG runs in fp32: about 12 minutes on 2 AVX2 cores (MGAN_VGG=none: the weight-free loss, a few minutes)"
    fi
  fi
fi
.venv/bin/mgan-fit examples/metalplates006 --views 0-6 --holdout 7,8 \
    --iters "${ITERS:-500}" ${REFINE:+--refine "$REFINE"} ${THREADS:+--threads "$THREADS"} ${FEATURE_VIEWS:+--feature-views "$FEATURE_VIEWS"} \
    --out out/quickstart --force
echo "results: out/quickstart/metalplates006 (summary.png, report.json, maps/, renders/, latent.npz)"
