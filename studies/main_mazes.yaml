# DT vs the default DT-Pro on both dense mazes, ten seeds each, so that the margin
# between them (about one DT-Pro seed spread with 4-5 seeds) is resolved or shown not to be.
#   dtpro sweep studies/main_mazes.yaml                       # 40 runs, --record, resumable
#   dtpro sweep studies/main_mazes.yaml --only maze2d-medium-dense
# fp32 on every machine (bf16 is emulated, ~6x slower, on a CPU without native bf16), so every seed of
# one design is one variant wherever it was trained; one torch thread per run.
name: main_mazes
preset: cpu
set: {bf16: false, num_threads: 1}
grid:
  - datasets: [maze2d-umaze-dense, maze2d-medium-dense]
    methods: [dtpro, dt]
    variants: [{}]
    seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
