# The peer DT baseline: Hugging Face's DecisionTransformerModel (`--method dt-transformers`,
# training/method/models/peer_dt.py) trained in our loop on our data, windows, sizes (CPU preset: 64 wide,
# 3 layers, 4 heads, K = 20), budget (4,000 steps of 64) and optimiser settings, scored by our
# evaluator on the same evaluation seeds (1000..1049) as our DT's ledger rows. Written with its rule
# before any of its runs (session 13).
#
# THE RULE, per dataset, with our DT's rows of today's default fp32 variant on the same dataset
# (results.default_variant) and Δ = mean(peer) − mean(ours) with its 95% stratified-bootstrap
# interval (training/lab/statistics.py, as the results tables):
#   - interval entirely above 0: OUR DT IS WEAK there, and every DT-Pro − DT margin on that dataset
#     is reported against the peer as well;
#   - interval entirely below 0: ours is stronger; the note must say which difference explains it;
#   - otherwise: ours matches the peer (DT means what the field means).
#
# Block 1: maze2d-medium-dense (session 13; our DT's ten rows exist). Block 2: hopper-medium, our DT
# and the peer, ten seeds each (our DT has no fp32 row there yet; the dataset comes from the
# committed behaviour_policies/hopper with `dtpro data make hopper-medium` or --make-data).
#   dtpro sweep studies/peer_dt.yaml --make-data
name: peer_dt
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [maze2d-medium-dense]
    methods: [dt-transformers]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  - datasets: [hopper-medium]
    methods: [dt, dt-transformers]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
