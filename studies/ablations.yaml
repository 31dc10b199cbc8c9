# The ablation and robustness studies (paper §5.3, App. D.2-D.3; what
# `scripts/ablation_study.sh` ran in session 6): each variant changes one key of the reference DT-Pro
# (the dataset config + CPU preset; training/lab/ablations.py assigns a row to its study by that key).
# DT and the default DT-Pro are the reference rows. fp32 (bf16=false) as in session 6, on a CPU without
# native bf16; the tables keep fp32 and bf16 rows apart. ~15 min per run in fp32 on one thread.
#   dtpro sweep studies/ablations.yaml                                      # maze2d-umaze-dense, seeds 0 1
#   dtpro sweep studies/ablations.yaml --seeds 2 3                          # more seeds
#   dtpro results --readme README.md    # then the tables (docs/results.md) and figures (docs/figures/)
name: ablations
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  # references first, then one study after another with all its seeds, so that a sweep cut short
  # leaves the earlier studies complete (run it again to resume)
  - datasets: [maze2d-umaze-dense]
    methods: [dt, dtpro]
    variants: [{}]
    seeds: [0, 1]
  - datasets: [maze2d-umaze-dense]
    methods: [dtpro]
    variants:
      - {subgoal_method: random}
      - {subgoal_method: fixed}
      - {contrastive_weight: 0}
      - {n_subgoals: 3}
      - {n_subgoals: 10}
      - {subgoal_noise_share: 0.2}
      - {subgoal_noise_share: 0.4}
      - {subgoal_noise_share: 0.6}
    seeds: [0, 1]
