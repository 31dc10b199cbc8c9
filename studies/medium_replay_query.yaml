# Does an in-support plan query rescue DT-Pro where the paper's query is wholly off the data's support?
# Written, with its rule, before any of its runs (session 14), after the first row of
# studies/medium_replay.yaml (DT-Pro seed 0: 3.9 against DT's 23.6) showed every run-time query of the
# paper's R̂ above the 100th percentile of the data's RTG (coverage diagnostic: p10 = p50 = p90 = 100,
# above the local (state, t) maximum on 100% of steps): hopper-medium-replay's best episode returns
# 1,290 and the paper's target is 3,600. That row is why this study exists; it is not one of its rows.
#
# Design: as studies/plan_query.yaml. One DT-Pro training per seed with plan_query=min_value (training is
# the paper design's bit for bit; V_τ, expectile 0.9, is fitted after plan coding on its own RNG
# streams), every row evaluated on the ledger's 50 evaluation seeds with the paper's query, V_τ(S_t, t)
# and min(R̂_t, V_τ): a paired comparison per seed. Ten seeds.
#
# THE RULE (applied as written once all ten seeds are in; training/lab/query_study.py computes it, as for
# studies/plan_query.yaml): with δ_s = score_c(s) − score_paper(s), c in {value, min_value}:
#   - c WINS on hopper-medium-replay if the one-sided paired t-test of mean δ > 0 has p < 0.05 AND
#     P(c > paper) over the seed scores is > 0.7; c LOSES if the two-sided 95% t interval of mean δ
#     lies below 0.
#   This study changes no default by itself (studies/plan_query.yaml decided the default: `paper`). If a
#   candidate wins, docs/results.md reports DT-Pro with that query against DT's ten medium-replay rows
#   (studies/medium_replay.yaml) beside the default's call, named as what it is: a query chosen after
#   seeing that the default's queries are off-support on this dataset.
#   dtpro sweep studies/medium_replay_query.yaml
name: medium_replay_query
preset: cpu
set: {bf16: false, num_threads: 1, plan_query: min_value}
grid:
  - datasets: [hopper-medium-replay]
    methods: [dtpro]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
