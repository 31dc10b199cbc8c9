# Issue 23, item 7: is attention-weight and residual dropout worth its cost?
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
