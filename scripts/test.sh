#!/usr/bin/env bash
# Sets up .venv if needed and runs the whole test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.cache/numba}"
mkdir -p test-output
exec .venv/bin/python -m pytest -q -m "not slow" "$@"
