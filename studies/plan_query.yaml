# The run-time plan query (training/method/models/plan_query.py; docs/decisions.md, "The plan query").
# Written, with its rule, before any of its runs (session 13).
#
# Question: does asking the plan encoder for an in-support return beat the paper's query R̂_t?
# Design: one DT-Pro training per seed with plan_query=min_value. The query changes nothing in
# training (stage 1, stage 2 and the encoder's z on the data are the paper design's, bit for bit; V_τ
# is fitted on its own RNG streams after plan coding), so every row is evaluated on the same 50
# evaluation seeds (1000..1049) three times: with the paper's query, with V_τ(S_t, t) ("value") and
# with min(R̂_t, V_τ) ("min_value", the row's own score). Per seed that is a paired comparison with
# everything else fixed. The row's diagnostics.plan_query holds the three scores and the coverage of
# each query; the paper-query score of seed s should equal the ledger's existing fp32 DT-Pro row of
# seed s (a check that the training path did not change; reported, not part of the rule).
# V_τ: expectile τ = 0.9, 3,000 Adam steps, fixed before the runs (never tuned on evaluation seeds).
#
# THE RULE (applied as written, whatever it says; training/lab/query_study.py computes it, and
# `dtpro results --readme README.md` puts it in docs/results.md):
#   For each dataset d and candidate c in {value, min_value}, with δ_s = score_c(s) − score_paper(s)
#   over the seeds of d (all ten, or the rule is not applied):
#   - c WINS on d if the one-sided paired t-test of mean δ > 0 has p < 0.05 AND the probability of
#     improvement P(c > paper) over the seed scores (training/lab/statistics.py) is > 0.7;
#   - c LOSES on d if the two-sided 95% t interval of mean δ lies entirely below 0.
#   c becomes the DT-Pro default (plan_query in the presets) iff it wins on at least one dataset and
#   loses on none, over ALL datasets of this file (blocks 1 and 2). If both qualify, the one with the
#   larger mean δ summed over the datasets. Otherwise the default stays "paper".
#   Reported beside it, not part of the rule: each mode against DT's ten rows on the same dataset
#   (Welch, P(improvement)), and real z against zeroed / shuffled z.
#
# Block 1: the dense mazes (session 13). Block 2: hopper-medium (next session; the dataset is made
# from the committed behaviour_policies/hopper with `dtpro data make hopper-medium`).
#   dtpro sweep studies/plan_query.yaml --make-data          # 30 runs, --record, resumable
#   dtpro sweep studies/plan_query.yaml --only maze2d-umaze-dense
name: plan_query
preset: cpu
set: {bf16: false, num_threads: 1, plan_query: min_value}
grid:
  - datasets: [maze2d-umaze-dense, maze2d-medium-dense]
    methods: [dtpro]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  - datasets: [hopper-medium]
    methods: [dtpro]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
