#!/usr/bin/env bash
# Fuzz a real `tessera serve` with Schemathesis (every operation, stateful links, and tests/stress/
# schemathesis_hooks.py's lone surrogates and non-ASCII digits); prints the run's summary and the number of
# 5xx answers.  Schemathesis is not a dependency of the project: give its `st` as ST=/path/to/st
# (e.g. python3 -m venv /tmp/st && /tmp/st/bin/pip install schemathesis; ST=/tmp/st/bin/st).
# Usage: scripts/fuzz_api.sh [--broker redis://127.0.0.1:6379/0?prefix=fuzz] [--max-time SECONDS] [--max-examples N]
set -euo pipefail
cd "$(dirname "$0")/.."
ST="${ST:-st}"
broker=()
max_time=600
examples=500
while [ $# -gt 0 ]; do
  case "$1" in
    --broker) broker=(--broker "$2"); shift 2 ;;
    --max-time) max_time="$2"; shift 2 ;;
    --max-examples) examples="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done
data="$(mktemp -d)"
port="$(.venv/bin/python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
TESSERA_RENDERER=fake TESSERA_MAX_QUEUED_JOBS=200 NUMBA_CACHE_DIR="$PWD/.cache/numba" \
  .venv/bin/python -m service.cli serve --port "$port" --workers 1 --data "$data" --log-level info "${broker[@]}" \
  > "$data/server.log" 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$port/healthz" > /dev/null && break; sleep 0.2; done
# from the temporary folder: Schemathesis keeps its crash cache (.schemathesis/) in the working directory
(cd "$data" && SCHEMATHESIS_HOOKS=tests.stress.schemathesis_hooks PYTHONPATH="$OLDPWD" "$ST" run "http://127.0.0.1:$port/openapi.json" \
  --checks all --max-time "$max_time" --max-examples "$examples" --seed 1 --workers 1 --report ndjson --report-dir "$data/report" \
  --suppress-health-check all --request-timeout 30) || true
echo "requests: $(grep -c '" [0-9][0-9][0-9]' "$data/server.log" || true), 5xx answers: $(grep -c '" 5[0-9][0-9]' \
  "$data/server.log" || true), tracebacks: $(grep -c Traceback "$data/server.log" || true) (log: $data/server.log)"
