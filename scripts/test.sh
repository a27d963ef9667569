#!/usr/bin/env bash
# Install with the dev extras, then run the default test suite (slow and GPU tests are
# skipped; run them with: .venv/bin/pytest -m slow, or -m gpu on a CUDA machine).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/pytest "$@"
