#!/usr/bin/env bash
# DT vs DT-Pro on hopper-medium and hopper-medium-delayed (DT-Pro there relabels RTG with the critic),
# seeds 0 and 1, same CPU budget (--preset cpu), in two parallel lanes of one torch thread each.
# Needs the behaviour policy (behaviour_policies/hopper/policy.npz, `dtpro data behaviour hopper`).
# Every run appends a line to the ledger; rerunning resumes unfinished runs. Logs: runs/logs/*.log
set -euo pipefail
cd "$(dirname "$0")/.."
DTPRO=${DTPRO:-.venv/bin/dtpro}
PRESET=${PRESET:-cpu}
mkdir -p runs/logs
for d in hopper-medium hopper-medium-delayed; do
  [ -f "datasets/$d.hdf5" ] || "$DTPRO" data make "$d" --no-progress
done
run() {  # dataset method seed
  if [ -f "runs/$1/$2-s$3/result.json" ]; then return 0; fi  # done (its ledger line is written)
  "$DTPRO" train --dataset "$1" --method "$2" --seed "$3" --preset "$PRESET" --set num_threads=1 \
    > "runs/logs/$1-$2-s$3.log" 2>&1
}
lane_a() { run hopper-medium dtpro 0; run hopper-medium dt 1; run hopper-medium-delayed dtpro 0; run hopper-medium-delayed dt 1; }
lane_b() { run hopper-medium dt 0; run hopper-medium dtpro 1; run hopper-medium-delayed dtpro 1; run hopper-medium-delayed dt 0; }
lane_a & a=$!
lane_b & b=$!
wait $a $b
"$DTPRO" results --readme README.md
