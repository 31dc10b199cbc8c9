# Does DT-Pro's margin over DT grow with the policy budget? (maze2d-medium-dense)
# The CPU preset trains 4,000 policy steps of batch 64 (256k window samples, ~1% of the paper's 100k x 256).
# Here 4x the samples as 4x the steps at the same batch (16,000 x 64; warm-up, learning rate and plan
# coding as in the preset), so a point differs from the preset's default rows in one key, stage2_steps,
# and compares with the umaze 16,000-step rows of session 4. Seeds fixed before the first run.
# Cost on the 2-core machine: ~4x a preset run, ~30-40 min per run on one lane.
#   dtpro sweep studies/budget_medium.yaml            # then `dtpro results --readme README.md`
# The 1x point of the figure is the main_mazes study's rows (the same variant at stage2_steps=4000).
name: budget_medium
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [maze2d-medium-dense]
    methods: [dtpro, dt]
    variants:
      - {stage2_steps: 16000}
    seeds: [0, 1, 2]
  # if time allows: the paper's 128-wide, 4-layer policy at the same 4x budget (the plan coder as in the preset)
  - datasets: [maze2d-medium-dense]
    methods: [dtpro, dt]
    variants:
      - {stage2_steps: 16000, embed_dim: 128, n_layers: 4, n_heads: 4}
    seeds: [0, 1, 2]
