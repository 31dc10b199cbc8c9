#!/usr/bin/env bash
# The ablation and robustness studies (docs/training.md) as a sweep of studies/ablations.yaml (dtpro sweep;
# docs/training.md, "Sweeps"), then their tables (docs/results.md, with the README's) and figures (docs/figures/).
# Arguments go to `dtpro sweep` (--dry-run, --seeds 2 3, ...).
set -euo pipefail; cd "$(dirname "$0")/.."; DTPRO=${DTPRO:-.venv/bin/dtpro}
"$DTPRO" sweep studies/ablations.yaml --make-data "$@"
[[ " $* " == *" --dry-run "* ]] || "$DTPRO" results --readme README.md > /dev/null
