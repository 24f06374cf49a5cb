#!/usr/bin/env bash
# Sets up .venv if needed and runs the service on the embedded SQLite store (no other server).
# Extra arguments go to `tessera serve` (e.g. --port 8080 --workers 4 --data /srv/tessera).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.cache/numba}"
exec .venv/bin/tessera serve "$@"
