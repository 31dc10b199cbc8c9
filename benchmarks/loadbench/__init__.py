"""The parts of ``benchmarks/bench_loadtest.py``: the naive baseline server, the model-only floor, the profiler."""
