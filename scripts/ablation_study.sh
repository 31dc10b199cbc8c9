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
# EXTRA: key=value settings added to every run (references included). Default: bf16=false on a CPU
# without native bf16, where bf16 autocast is ~6x slower than fp32 (docs/training.md, "Speed
# choices"); the tables keep fp32 and bf16 rows apart, each with its own references.
if [ -z "${EXTRA+set}" ]; then
  EXTRA=""
  PYBIN=${PYBIN:-.venv/bin/python}
  if [ -x "$PYBIN" ] && [ "$("$PYBIN" -c 'from training.trainer import native_bf16; print(native_bf16())' 2>/dev/null)" = "False" ]; then
    EXTRA="bf16=false"
    echo "this CPU has no native bf16: every run adds bf16=false (set EXTRA= to override)"
  fi
fi

datasets=("$@")
[ ${#datasets[@]} -gt 0 ] || datasets=(maze2d-umaze-dense)
need_data "${datasets[@]}"
specs=()
for ds in "${datasets[@]}"; do
  # references first, then one study after another with all its seeds, so that a study cut short by
  # the end of a session leaves the earlier studies complete (rerun to resume)
  for s in $SEEDS; do specs+=("$ds dt $s $EXTRA" "$ds dtpro $s $EXTRA"); done
  for kv in subgoal_method=random subgoal_method=fixed contrastive_weight=0 n_subgoals=3 n_subgoals=10 \
            subgoal_noise_share=0.2 subgoal_noise_share=0.4 subgoal_noise_share=0.6; do
    for s in $SEEDS; do specs+=("$ds dtpro $s $EXTRA $kv"); done
  done
done
# ~10 min per DT-Pro run on one lane with native bf16 (sessions 4/5), ~15 in fp32 on the AVX2 EPYC
# of session 6; two lanes.
per=10; [ -n "$EXTRA" ] && per=15
echo "ablation study: ${#specs[@]} runs (runs already in the ledger are skipped);" \
     "expect ~$(( ${#specs[@]} * per / 2 )) min on 2 cores if none is recorded yet"
lanes "${specs[@]}"
"$DTPRO" results --ablations --datasets "${datasets[@]}" --doc docs/ablations.md --figures docs/ablations > /dev/null
echo "wrote docs/ablations.md and docs/ablations/*.png"
