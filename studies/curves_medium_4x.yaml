# Learning curves at 4x the CPU preset's policy budget on maze2d-medium-dense, DT and DT-Pro: is the
# budget reversal (at 16,000 steps DT 27.5 ± 2.9 against DT-Pro 18.7 ± 4.7, n = 3, studies/budget_medium.yaml)
# DT-Pro peaking early and decaying, or never rising? Every run evaluates every 2,000 policy steps on the
# evaluation seeds (1000..1049) and its row carries the curve (`learning_curve`); the reported score is
# still the last checkpoint's, never a checkpoint picked on those seeds. eval_every is not hashed, so
# these rows are the budget study's variants (e033b6859e3c DT-Pro, f07bc2b1d88a DT): with seeds 0-2
# there, n = 8 per method at 4x. Seeds fixed before any of these runs (session 13).
# Cost: ~4x a preset run plus 7 evaluations, ~45-60 min per run on one lane.
#   dtpro sweep studies/curves_medium_4x.yaml
name: curves_medium_4x
preset: cpu
set: {bf16: false, num_threads: 1, eval_every: 2000}
grid:
  - datasets: [maze2d-medium-dense]
    methods: [dtpro, dt]
    variants:
      - {stage2_steps: 16000}
    seeds: [3, 4, 5, 6, 7]
