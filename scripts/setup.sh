#!/usr/bin/env bash
# Creates .venv with Tessera and its test/bench dependencies (reinstalled only when pyproject.toml changed)
# and compiles the renderer's kernels, saying what it does at least every 10 s.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# progress PID WHAT [LOG]: until process PID ends, print every 5 s how long WHAT has taken, and with a pip
# LOG, what pip is doing (the phase, the package, how many it has resolved).
progress() {
  local pid=$1 what=$2 log=${3:-} t0=$SECONDS tick=0
  while kill -0 "$pid" 2>/dev/null; do
    sleep 1
    tick=$((tick + 1))
    [ $((tick % 5)) -eq 0 ] || continue
    if [ -z "$log" ]; then
      echo "  $what ($((SECONDS - t0)) s)"
      continue
    fi
    awk -v t=$((SECONDS - t0)) -v what="$what" '
      function pkg(path,  f, a) { f = path; sub(/.*\//, "", f); split(f, a, "-"); return a[1] }
      /^Collecting /                       { n++; now = "resolving " $2 }
      /^Processing /                       { n++; now = "resolving " pkg($2) }
      /^ *(Downloading|Using cached) /     { now = "downloading " pkg($2) }
      /^Obtaining |^  (Installing build dependencies|Getting requirements|Preparing (editable )?metadata)/ {
                                             now = "preparing Tessera itself" }
      /^ *Building (wheel|editable) for /  { now = "building " $4 }
      /^Installing collected packages:/    { now = "installing " (gsub(/,/, ",") + 1) " packages" }
      /^Successfully installed /           { now = "installed" }
      END { printf "  %s: %s (%d packages resolved, %d s)\n", what, now ? now : "starting", n, t }' "$log"
  done
}

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv &
  venv_pid=$!
  progress "$venv_pid" "creating .venv"
  wait "$venv_pid"
fi
stamp=.venv/.tessera-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Tessera and its dependencies into .venv with pip (about a minute on a fresh machine; log: .venv/pip.log)"
  : > .venv/pip.log
  { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install -e '.[test,bench]'; } \
    >> .venv/pip.log 2>&1 &
  pip_pid=$!
  progress "$pip_pid" pip .venv/pip.log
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
