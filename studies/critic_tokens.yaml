# Algorithm 2 in full for sparse rewards (docs/decisions.md, "Algorithm 2 in full"):
# DT-Pro with the critic's R̃ in the RTG tokens and the plan encoder's input (rtg_tokens: critic; at run
# time R̂ counts down by the critic's causal share of each step), against today's partial use (the
# critic's R̃ for plan search and decoder targets only: the DT-Pro rows of studies/hopper_delayed.yaml).
# Everything else is that study's: hopper-medium-delayed, the CPU preset, fp32, one torch thread, the
# dataset's config (rtg_source critic, target 3600), seeds 0-6. The critic and plan search are the same
# per seed in both (stage 1's seed, no dependence on rtg_tokens), so the seeds pair.
# Written, with its rule, before any of its runs (session 15).
#
# THE RULE (applied as written once all seven seeds have rows; before that it reads "not called"):
#   With d_s = score(critic tokens, seed s) − score(data tokens, seed s) for s = 0..6:
#   - ADOPT rtg_tokens=critic as the sparse path's default (training/configs/*-delayed.json) if the
#     paired two-sided 95% t interval of d lies above 0 and the one-sided Welch p (critic > data) < 0.05;
#   - it HURTS if that interval lies below 0;
#   - otherwise no difference is resolved at n = 7 and the default stays rtg_tokens=data.
#   Reported beside it, not part of the rule: both against DT (hopper_delayed.yaml's DT rows), P(critic
#   tokens > data tokens), and the z check (real − zeroed and real − shuffled z, paired t intervals).
# ~28 min per run here (the critic, plan coding and a 50-episode Hopper evaluation three times).
#   dtpro sweep studies/critic_tokens.yaml --make-data
name: critic_tokens
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [hopper-medium-delayed]
    methods: [dtpro]
    variants: [{rtg_tokens: critic}]
    seeds: [0, 1, 2, 3, 4, 5, 6]
