#!/usr/bin/env bash
# The ablation and robustness studies of issue 14 (paper §5.3, App. D.2-D.3), as ledger rows.
#
#   bash scripts/ablation_study.sh [DATASET...]     # default: maze2d-umaze-dense; SEEDS="0 1" by default
#
# Each study varies one key of the reference DT-Pro (the dataset config + CPU preset; see
# training/ablations.py): subgoal selection (random, fixed interval), no contrastive regularizer
# (contrastive_weight=0), number of subgoals (3 and 10 next to the default), noisy subgoal labels
# (20/40/60%, N(0, 1 dataset state std^2), training/subgoal_noise.py). The DT and default DT-Pro
# reference rows come from `scripts/plan_study.sh main` (same seeds, run here too if missing).
# Runs are --record --skip-if-recorded: rerunning resumes (finished runs skipped, unfinished ones
# continue from their checkpoints); the tree must be committed and clean. At the end the tables go to
# docs/ablations.md and the figures to docs/ablations/.
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS=${SEEDS:-"0 1"}
source scripts/lib_runs.sh

datasets=("$@")
[ ${#datasets[@]} -gt 0 ] || datasets=(maze2d-umaze-dense)
need_data "${datasets[@]}"
specs=()
for ds in "${datasets[@]}"; do
  for s in $SEEDS; do
    specs+=("$ds dt $s" "$ds dtpro $s")
    specs+=("$ds dtpro $s subgoal_method=random" "$ds dtpro $s subgoal_method=fixed")
    specs+=("$ds dtpro $s contrastive_weight=0")
    specs+=("$ds dtpro $s n_subgoals=3" "$ds dtpro $s n_subgoals=10")
    for share in 0.2 0.4 0.6; do specs+=("$ds dtpro $s subgoal_noise_share=$share"); done
  done
done
# ~10 min per DT-Pro run, ~8 per DT run on one lane (session 4/5 wall times); two lanes.
echo "ablation study: ${#specs[@]} runs (reference rows already in the ledger are skipped);" \
     "expect ~$(( ${#specs[@]} * 10 / 2 )) min on 2 cores if none is recorded yet"
lanes "${specs[@]}"
"$DTPRO" results --ablations --datasets "${datasets[@]}" --doc docs/ablations.md --figures docs/ablations > /dev/null
echo "wrote docs/ablations.md and docs/ablations/*.png"
