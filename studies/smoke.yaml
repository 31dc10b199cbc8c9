# Two tiny runs (DT and DT-Pro, a handful of steps, one evaluation episode): checks that a sweep works
# on this machine in well under a minute; tests/test_sweep.py runs it on a tiny dataset.
#   dtpro sweep studies/smoke.yaml --ledger runs/ledger.jsonl
name: smoke
preset: smoke
set: {bf16: false, eval_episodes: 1}
grid:
  - datasets: [maze2d-umaze-dense]
    methods: [dt, dtpro]
    variants: [{}]
    seeds: [0]
