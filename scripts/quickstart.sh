#!/usr/bin/env bash
# Quickstart: install, then run the main job on the bundled example.
# For now that is re-rendering the example's ground-truth maps under its capture views and
# printing the per-view error (mgan-fit takes this place once the generator is trained).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/mgan-render examples/metalplates006/maps --capture examples/metalplates006 \
    --out out/quickstart
echo "results: out/quickstart (compare.png, metrics.json, NN.png)"
