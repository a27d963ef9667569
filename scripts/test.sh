#!/usr/bin/env bash
# Install with the dev extras, lint with ruff, then run the default test suite (slow and GPU
# tests are skipped; run them with: .venv/bin/pytest -m slow, or -m gpu on a CUDA machine).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# lint first (pyproject.toml [tool.ruff]); a finding stops the run before the tests
.venv/bin/ruff check .
exec .venv/bin/pytest "$@"
