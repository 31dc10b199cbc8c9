#!/usr/bin/env bash
# Install dtpro with its dev extras into ./.venv and run the whole test suite.
# This is the README's test command and what CI runs; it needs nothing installed beforehand
# except python3 (>= 3.10) with venv and pip.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# torch is pinned in pyproject (train extra); on a plain PyPI machine set DTPRO_TORCH_INDEX to the
# CPU wheel index to get the CPU build of that version (README "Installing by hand").
if [ -n "${DTPRO_TORCH_INDEX:-}" ]; then
  .venv/bin/pip install --quiet torch==2.13.0 --index-url "$DTPRO_TORCH_INDEX"
fi
.venv/bin/pip install --quiet -c constraints.txt -e '.[dev]'
.venv/bin/ruff check .
exec .venv/bin/pytest -q "$@"
