#!/usr/bin/env bash
# Sets up everything the tests need on a fresh machine (.venv, Chromium and redis-server from
# Debian when missing) and runs the test suite, as CI does: every test but the `slow` ones (hypothesis runs
# with fresh random examples, wide parameter sweeps), or with `--all` first, those too.  Extra arguments
# go to pytest.  The 25 slowest tests are listed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
select=(-m "not slow")
if [ "${1:-}" = "--all" ]; then
  select=()
  shift
fi
need_apt=()
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v redis-server >/dev/null 2>&1 || need_apt+=(redis-server)
apt_pid=""
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "installing ${need_apt[*]} (Debian packages) for the browser and Redis tests, while .venv is set up"
  export DEBIAN_FRONTEND=noninteractive
  # in the background: apt and pip mostly wait on the network and the disk, so on a fresh machine the two
  # overlap instead of adding up
  ( $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null ) &
  apt_pid=$!
fi
./scripts/setup.sh
if [ -n "$apt_pid" ] && ! wait "$apt_pid"; then
  echo "test: apt-get install ${need_apt[*]} failed" >&2
  exit 1
fi
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$PWD/.cache/numba}"
mkdir -p test-output
exec .venv/bin/python -m pytest -q --durations=25 ${select[@]+"${select[@]}"} "$@"
