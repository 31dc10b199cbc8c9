#!/usr/bin/env bash
# DT-Pro vs DT on maze2d-umaze-dense, same CPU budget (--preset cpu), seeds 0 and 1, in two
# parallel lanes of one torch thread each (2 cores). Each run appends a line to the ledger;
# rerunning resumes unfinished runs from their checkpoints. Logs: runs/logs/*.log
set -euo pipefail
cd "$(dirname "$0")/.."
DTPRO=${DTPRO:-.venv/bin/dtpro}
SEEDS=${SEEDS:-"0 1"}
mkdir -p runs/logs
[ -f datasets/maze2d-umaze-dense.hdf5 ] || "$DTPRO" data make maze2d-umaze-dense
run() {  # method seed
  "$DTPRO" train --dataset maze2d-umaze-dense --method "$1" --seed "$2" --preset cpu --set num_threads=1 \
    > "runs/logs/umaze-$1-s$2.log" 2>&1
}
lane() {  # first-method
  local other; [ "$1" = dtpro ] && other=dt || other=dtpro
  local i=0
  for s in $SEEDS; do
    if [ $((i % 2)) -eq 0 ]; then run "$1" "$s"; else run "$other" "$s"; fi
    i=$((i + 1))
  done
}
lane dtpro & a=$!
lane dt & b=$!
wait $a $b
"$DTPRO" results --readme README.md
