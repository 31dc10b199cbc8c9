# The sparse-reward path with today's design. hopper-medium-delayed (DT's delayed-return
# variant: every reward moved to the episode's last step), DT vs DT-Pro whose plan search runs on the
# return-decomposition critic's relabelled returns-to-go (rtg_source: critic, this dataset's own config),
# fused layout, standardized z. Its old rows are from the first (separate, linear z) design and dirty trees.
# Needs the dataset: `dtpro data make hopper-medium-delayed` (from behaviour_policies/hopper; or --make-data).
# fp32 so that rows from any machine are one variant. Seeds fixed before the first run.
# Since session 11 an fp32 run's critic is fp32 too (critic_numerics: run); DT-Pro rows trained before
# that (their critic in bf16 whatever bf16 said) are the critic_numerics=bf16 variant, e.g. f3797b284eaf
# for seed 0, and this study's DT-Pro trials now hash anew (seed 0: 0288a59598e0). DT rows are unchanged.
# Seeds 3 to 6 were added in session 12, before any of them was run, because three seeds at DT-Pro's
# spread (std 36) decide nothing; every seed's row is reported.
#   dtpro sweep studies/hopper_delayed.yaml --make-data
name: hopper_delayed
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [hopper-medium-delayed]
    methods: [dtpro, dt]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6]
