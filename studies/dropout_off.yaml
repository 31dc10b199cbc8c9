# Is attention-weight and residual dropout worth its cost?
# Measured before this study: with all dropout off a CPU-preset policy step is 0.65x the default's
# (benchmarks/results/policy_throughput_cpu.json, dropout_share_alone 0.35). Table 4 lists only an
# embedding dropout of 0.1; this variant keeps that and turns the other two off.
#
# Decision rule, written before the first run of this study (session 8, 2026-12-17):
# adopt attn_dropout=0, resid_dropout=0 as the new default (its own hash) only if
#   (a) on each maze, the variant's mean over seeds 0-2 >= the default's mean over the same seeds
#       minus the default's sample std over all its fp32 seeds
#       (umaze: 42.3 - 4.3 = 38.0; medium: 18.0 - 3.8 = 14.2), and
#   (b) at least 5 of its 6 rows use their plan (real z above both zeroed and shuffled z), and
#   (c) its measured policy step time is below the default's (bench_policy_throughput.py).
# Otherwise the default stays as it is and this study is reported as a negative result.
name: dropout_off
preset: cpu
# fp32 on every machine: a study whose seeds are trained on different CPUs (AVX2 or AMX) or GPUs stays
# one variant, and pairs with the default's fp32 rows.
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [maze2d-umaze-dense, maze2d-medium-dense]
    methods: [dtpro]
    variants:
      - {attn_dropout: 0.0, resid_dropout: 0.0}
    seeds: [0, 1, 2]
# Result (session 8, rows at 8b686d1): NOT adopted. Seeds 0-2, real z (zeroed / shuffled):
#   umaze  45.8 (42.0/27.5), 27.7 (9.4/-2.0), 24.3 (16.9/12.3): mean 32.6 < 38.0, rule (a) fails
#   medium 21.7 (-0.5/-2.8), 16.0 (9.2/4.6), 4.3 (5.4/1.9):     mean 14.0 < 14.2, rule (a) fails
# 5 of 6 use their plan (b holds); the step is cheaper (c holds), but the score does not hold.
