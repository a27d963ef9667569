#!/usr/bin/env bash
# Creates .venv (if missing) and installs the toolkit into it, editable, with its extras.
#   EXTRAS    extras to install (default: train,export,dev)
#   TORCH     torch requirement installed first (default: torch==2.13.0, the CPU build on
#             this project's machines; elsewhere use e.g.
#             TORCH="torch --index-url https://download.pytorch.org/whl/cpu")
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS:-train,export,dev}"
TORCH="${TORCH:-torch==2.13.0}"
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
pip_q() { .venv/bin/pip install -q --disable-pip-version-check "$@" 2>&1 | grep -v '^WARNING: Location' || true; }
pip_q --upgrade pip setuptools wheel
if [[ ",$EXTRAS," == *",train,"* || ",$EXTRAS," == *",export,"* ]]; then
  # torch first, so that the package's torch>=2.1 range is already met (no CUDA build pulled)
  .venv/bin/python -c "import torch" 2>/dev/null || pip_q $TORCH
fi
pip_q -e ".[${EXTRAS}]"
.venv/bin/python -c "import mgan_runtime, mgan_training" >/dev/null
