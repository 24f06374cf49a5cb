#!/usr/bin/env bash
# Creates .venv with Tessera and its test/bench dependencies (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
.venv/bin/python -m pip install -q -e '.[test,bench]' 2>&1 | grep -v -e "is ignored" -e "^ *$" || true
.venv/bin/python -c "import renderer, service, numba, embreex, OpenImageIO" 
