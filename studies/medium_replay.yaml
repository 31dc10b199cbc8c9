# medium-replay: the regime where the paper claims most (Table 1: hopper-medium-replay DT 43.3 ± 23.9,
# DT-Pro 92.9 ± 2.2, a gap of +49.6; walker2d-medium-replay 58.9 ± 7.1 against 76.0 ± 1.9).
# Written, with its rule, before any of its runs (session 14).
#
# The data: D4RL's medium-replay is "the replay buffer of a policy trained up to the medium level". Ours
# is the same recipe on our own SAC (training/datagen/behaviour_sac.py): a run from scratch, random
# warm-up included, stopped at the first evaluation reaching the D4RL medium level, with an actor
# snapshot every 10,000 steps committed in behaviour_policies/<env>/replay_snapshots/ and the dataset
# rebuilt from them (`dtpro data make <env>-medium-replay`, seeded rollouts of the run's schedule). So it
# has D4RL's mixture of policy levels (random to medium), not D4RL's size: our SAC reaches the level
# sooner than D4RL's did (hopper ~120k steps against D4RL's 402k), and `--replay-steps 402000` would
# fill the rest with policies better than medium (docs/datasets.md). The run that made the committed
# snapshots is a new SAC run (SAC is not bit-reproducible across machines); `hopper-medium` stays the
# session-2 actor's data.
#
# Design: DT and DT-Pro as shipped (the CPU preset, today's default DT-Pro: the paper's plan query,
# n_subgoals 5 from training/configs/<dataset>.json), fp32, one torch thread, ten seeds each, scored on
# the ledger's 50 evaluation seeds (1000..1049) with the paper's target (hopper 3600, walker2d 4000).
# Every DT-Pro row also scores zeroed z and shuffled z on the same episodes.
#
# THE RULE (applied as written once a dataset has all ten seeds of both methods; before that the row
# reads "not called"):
#   With Δ = mean(DT-Pro) − mean(DT) over the seeds and its 95% stratified-bootstrap interval
#   (training/lab/statistics.py, as the results tables) and Welch's two-sided p:
#   - DT-Pro HELPS on d if the interval lies above 0 and p < 0.05;
#   - DT-Pro HURTS on d if the interval lies below 0 and p < 0.05;
#   - otherwise they TIE (no difference resolved at n = 10).
#   "The plan does the work" on d only if, over DT-Pro's ten seeds, the paired differences real − zeroed z
#   AND real − shuffled z both have a two-sided 95% t interval above 0. A HELPS without it is reported as
#   "DT-Pro helps, but its plan is not shown to be the reason".
#   Reported beside it, not part of the rule: the paper's gap against our interval, P(DT-Pro > DT),
#   and the coverage diagnostics of the plan query (docs/results.md).
#
# Block 1: hopper-medium-replay (session 14). Block 2: walker2d-medium-replay, once its snapshots are
# committed (SAC to the walker2d medium level, ~260k steps).
#   dtpro sweep studies/medium_replay.yaml --make-data
name: medium_replay
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [hopper-medium-replay]
    methods: [dtpro, dt]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  - datasets: [walker2d-medium-replay]
    methods: [dtpro, dt]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
