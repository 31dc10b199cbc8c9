#!/usr/bin/env bash
# Install dtpro (data extras) into ./.venv and run the main job on the bundled default:
# generate the maze2d-umaze-dense dataset (1M steps by the D4RL recipe), its reference scores,
# and print its statistics. Extra arguments go to `dtpro data make` (e.g. --steps 100000).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install --quiet -e '.[data]'
.venv/bin/dtpro data make maze2d-umaze-dense "$@"
.venv/bin/dtpro data info maze2d-umaze-dense
