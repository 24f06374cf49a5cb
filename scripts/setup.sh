#!/usr/bin/env bash
# Creates .venv with Tessera and its test/bench dependencies (reinstalled only when pyproject.toml changed)
# and compiles the renderer's kernels, saying what it does at least every 10 s.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# pip_progress LOG PID: until process PID ends, print every 5 s what pip's LOG says it is doing.
pip_progress() {
  local log=$1 pid=$2 t0=$SECONDS tick=0
  while kill -0 "$pid" 2>/dev/null; do
    sleep 1
    tick=$((tick + 1))
    [ $((tick % 5)) -eq 0 ] || continue
    awk -v t=$((SECONDS - t0)) '
      /^Collecting /                    { n++; what = "resolving " $2 }
      /^ *(Downloading|Using cached) /  { what = "downloading " $2 }
      /^Building wheels? for /          { what = "building " $NF }
      /^Installing collected packages:/ { what = "installing " (gsub(/,/, ",") + 1) " packages" }
      /^Successfully installed /        { what = "installed" }
      END { printf "  pip: %s (%d packages resolved, %d s)\n", what ? what : "starting", n, t }' "$log"
  done
}

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv
fi
stamp=.venv/.tessera-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Tessera and its dependencies into .venv with pip (about a minute on a fresh machine; log: .venv/pip.log)"
  : > .venv/pip.log
  { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install -e '.[test,bench]'; } \
    >> .venv/pip.log 2>&1 &
  pip_pid=$!
  pip_progress .venv/pip.log "$pip_pid"
  if ! wait "$pip_pid"; then
    tail -n 40 .venv/pip.log
    echo "setup: pip install failed (full log in .venv/pip.log)" >&2
    exit 1
  fi
  echo "setup: pip done"
  echo "$want" > "$stamp"
fi
.venv/bin/python -c "import renderer, service, numba, embreex, OpenImageIO"
# Bytecode for our own sources even where PYTHONDONTWRITEBYTECODE is set (about 40 ms per fresh process).
.venv/bin/python -m compileall -q renderer service bench >/dev/null || true
# The renderer's kernels compiled ahead of time (renderer/aot.py: one process per core, progress as it goes;
# nothing to do when the sources have not changed).  Without them renders use numba's JIT.
NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.cache/numba}" .venv/bin/python -m renderer.aot build || true
