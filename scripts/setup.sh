#!/usr/bin/env bash
# Creates .venv with Tessera and its test/bench dependencies; reinstalls only when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.tessera-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "installing Tessera and its dependencies into .venv (log: .venv/pip.log)"
  if ! { .venv/bin/python -m pip install -q --upgrade pip && .venv/bin/python -m pip install -q -e '.[test,bench]'; } > .venv/pip.log 2>&1; then
    tail -n 40 .venv/pip.log
    echo "setup: pip install failed (full log in .venv/pip.log)" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
.venv/bin/python -c "import renderer, service, numba, embreex, OpenImageIO"
# Bytecode for our own sources even where PYTHONDONTWRITEBYTECODE is set (about 40 ms per fresh process).
.venv/bin/python -m compileall -q renderer service bench >/dev/null || true
# The renderer's kernels compiled ahead of time (renderer/aot.py, about 30 s when the sources changed,
# nothing otherwise): a fresh render then skips numba's start-up.  Without them renders use numba's JIT.
NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.cache/numba}" .venv/bin/python -m renderer.aot build || true
