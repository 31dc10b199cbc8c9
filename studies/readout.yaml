# The readout study (what `scripts/plan_study.sh readout` ran, session 4): where the policy
# reads its action (token layout) x how z is embedded, on maze2d-umaze-dense, seeds 0 and 1, with DT
# as the reference. bf16 autocast on, as those rows were trained (the default then; on a CPU without
# native bf16 it is emulated, ~6x slower, and `bf16: false` makes it another, fp32 variant).
# ~55 min on 2 cores with native bf16 (10 runs, two at a time).
name: readout
preset: cpu
set: {bf16: true, num_threads: 1}
grid:
  - datasets: [maze2d-umaze-dense]
    methods: [dt]
    variants: [{}]
    seeds: [0, 1]
  - datasets: [maze2d-umaze-dense]
    methods: [dtpro]
    variants:
      - {plan_token_mode: fused, plan_embed: mlp}
      - {plan_token_mode: before_state, plan_embed: mlp}
      - {plan_token_mode: separate, plan_embed: mlp}
      - {plan_token_mode: fused, plan_embed: linear}
    seeds: [0, 1]
