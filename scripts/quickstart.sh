#!/usr/bin/env bash
# The main job on the bundled default: install the serving half (no torch) into ./.venv, start
# `dtpro serve` on the committed default bundle (exported_models/maze2d-umaze-dense), drive one
# PointMaze episode through it over HTTP with `dtpro drive`, print its return and normalized
# score, and stop the server. Extra arguments go to `dtpro drive` (e.g. --episodes 5 --seed 3).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
  echo "dtpro needs Python >= 3.11 (the pinned numpy needs it); $PY is $("$PY" -V 2>&1). Set PYTHON=python3.11 or newer." >&2
  exit 1
}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install --quiet -c constraints.txt -e '.[serve,data]'
PORT=${DTPRO_PORT:-$(.venv/bin/python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
.venv/bin/dtpro serve --host 127.0.0.1 --port "$PORT" --log-level warning &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; wait $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do  # wait for /readyz (models loaded and warmed)
  if .venv/bin/python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:$PORT/readyz', timeout=1)" 2>/dev/null; then
    break
  fi
  kill -0 $SERVER 2>/dev/null || { echo "server exited" >&2; exit 1; }
  sleep 0.5
done
.venv/bin/dtpro drive --url "http://127.0.0.1:$PORT" "$@"
