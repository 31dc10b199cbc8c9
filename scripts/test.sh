#!/usr/bin/env bash
# Install dtpro with its dev extras into ./.venv and run the whole test suite.
# This is the README's test command and what CI runs; it needs nothing installed beforehand
# except python3 (>= 3.11) with venv and pip.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
  echo "dtpro needs Python >= 3.11 (the pinned numpy needs it); $PY is $("$PY" -V 2>&1). Set PYTHON=python3.11 or newer." >&2
  exit 1
}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# torch is pinned in pyproject (train extra); on a plain PyPI machine set DTPRO_TORCH_INDEX to the
# CPU wheel index to get the CPU build of that version (README "Installing by hand").
if [ -n "${DTPRO_TORCH_INDEX:-}" ]; then
  .venv/bin/pip install --quiet torch==2.13.0 --index-url "$DTPRO_TORCH_INDEX"
fi
.venv/bin/pip install --quiet -c constraints.txt -e '.[dev]'
.venv/bin/ruff check .
if [ $# -gt 0 ]; then exec .venv/bin/pytest -q "$@"; fi
# The whole suite: the schemathesis file in a second interpreter. CPython 3.11.7 (this machine's) leaks
# the AST builder's recursion counter when one ast.parse fails deep in the stack (cpython#106905,
# fixed in 3.11.8); after that every ast.parse in the process raises "SystemError: AST constructor
# recursion depth mismatch". An earlier test's Hypothesis run can leave it so, and the schemathesis
# fixture is the next to parse (seen once in two full runs, never with the file alone).
# Two workers (pytest-xdist; DTPRO_TEST_WORKERS=0 runs in one process), the container tests grouped on
# one of them (tests/conftest.py); the 15 slowest tests are listed at the end of the run.
workers=${DTPRO_TEST_WORKERS:-2}
status=0
.venv/bin/pytest -q -n "$workers" --dist loadgroup --durations=15 --ignore=tests/test_server_schemathesis.py || status=$?
.venv/bin/pytest -q -p no:cacheprovider tests/test_server_schemathesis.py || status=$((status ? status : $?))
exit $status
