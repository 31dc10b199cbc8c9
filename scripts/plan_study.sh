#!/usr/bin/env bash
# The DT-Pro studies as sweeps of their study files (dtpro sweep; docs/training.md, "Sweeps"), then the
# README table from the ledger. Arguments after the study go to `dtpro sweep` (--dry-run, --only, --seeds).
#   bash scripts/plan_study.sh readout       # studies/readout.yaml: token layout x z embedding (docs/training.md)
#   bash scripts/plan_study.sh main_mazes    # studies/main_mazes.yaml: DT vs DT-Pro, 10 seeds, both mazes
set -euo pipefail; cd "$(dirname "$0")/.."; DTPRO=${DTPRO:-.venv/bin/dtpro}
"$DTPRO" sweep "studies/${1:?usage: $0 STUDY [dtpro sweep options]}.yaml" --make-data "${@:2}"
[[ " $* " == *" --dry-run "* ]] || "$DTPRO" results --readme README.md
