# Shared by scripts/plan_study.sh and scripts/ablation_study.sh (sourced, from the repository root).
# run DATASET METHOD SEED [key=value ...]: one --record --skip-if-recorded run, log in runs/logs/.
# lanes SPEC...: the runs alternately on two lanes of one torch thread each (2 cores).
# need_data DATASET...: generate the datasets that are missing.
DTPRO=${DTPRO:-.venv/bin/dtpro}
PRESET=${PRESET:-cpu}
SEEDS=${SEEDS:-"0 1 2"}
mkdir -p runs/logs

run() {  # dataset method seed [key=value ...]
  local ds=$1 method=$2 seed=$3 tag="" sets=()
  shift 3
  for kv in "$@"; do sets+=(--set "$kv"); tag="$tag-${kv//=/-}"; done
  local dir="runs/$ds/$method$tag-s$seed"
  echo "$(date -u +%H:%M:%S) start $dir"
  "$DTPRO" train --dataset "$ds" --method "$method" --seed "$seed" --preset "$PRESET" --record --skip-if-recorded \
    --run-dir "$dir" --set num_threads=1 "${sets[@]}" > "runs/logs/$ds-$method$tag-s$seed.log" 2>&1
  echo "$(date -u +%H:%M:%S) done  $dir"
}

lanes() {  # each argument is one run's "dataset method seed [key=value ...]"; alternate between two lanes
  local a=() b=() i=0
  for spec in "$@"; do
    if [ $((i % 2)) -eq 0 ]; then a+=("$spec"); else b+=("$spec"); fi
    i=$((i + 1))
  done
  ( for s in "${a[@]}"; do run $s; done ) & local pa=$!
  ( for s in ${b[@]+"${b[@]}"}; do run $s; done ) & local pb=$!
  wait $pa $pb
}

need_data() { for d in "$@"; do [ -f "datasets/$d.hdf5" ] || "$DTPRO" data make "$d" --no-progress; done; }

