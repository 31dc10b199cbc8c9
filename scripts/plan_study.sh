#!/usr/bin/env bash
# The DT-Pro studies of issue 13, as ledger rows (--record: the tree must be committed and clean).
#
#   bash scripts/plan_study.sh readout            # maze2d-umaze-dense: token layout x z embedding, 2 seeds
#   bash scripts/plan_study.sh main DATASET...    # DT vs default DT-Pro, seeds 0 1 2 (SEEDS=...)
#
# Two lanes of one torch thread each (2 cores). A run whose exact config (seed included) already has
# a row in benchmarks/ledger.jsonl is skipped (--skip-if-recorded), so rerunning after an
# interruption resumes: unfinished runs continue from their checkpoints. Datasets missing from
# datasets/ are generated first. Logs: runs/logs/<run>.log.
# Wall time on the 2-core dev machine (two lanes, session 4): a CPU-preset run is 7-10 min (DT) and
# 9-13 min (DT-Pro, plan coding and three evaluations included); the readout study (10 runs) is
# ~55 min, `main` (6 runs) ~35 min per dataset.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib_runs.sh

case "${1:-}" in
  readout)
    ds=maze2d-umaze-dense
    need_data $ds
    specs=()
    for s in 0 1; do
      specs+=("$ds dt $s")
      for mode in fused before_state separate; do specs+=("$ds dtpro $s plan_token_mode=$mode plan_embed=mlp"); done
      specs+=("$ds dtpro $s plan_token_mode=fused plan_embed=linear")
    done
    echo "readout study: ${#specs[@]} runs, expect ~55 min on 2 cores"
    lanes "${specs[@]}"
    ;;
  main)
    shift
    [ $# -gt 0 ] || { echo "usage: $0 main DATASET..." >&2; exit 2; }
    need_data "$@"
    specs=()
    for ds in "$@"; do for s in $SEEDS; do specs+=("$ds dtpro $s" "$ds dt $s"); done; done
    echo "main study: ${#specs[@]} runs, expect ~35 min per dataset on 2 cores (7-13 min per run, two at a time)"
    lanes "${specs[@]}"
    ;;
  *)
    echo "usage: $0 readout | main DATASET..." >&2
    exit 2
    ;;
esac
"$DTPRO" results --readme README.md
