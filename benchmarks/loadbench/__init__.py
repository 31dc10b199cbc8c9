"""The parts of ``benchmarks/bench_loadtest.py``: the naive baseline server, the peers, the model-only floor,
the profiler, the servers it starts beside ours (:mod:`loadbench.servers`) and its report (:mod:`loadbench.report`)."""
