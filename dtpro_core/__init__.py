"""What training and serving share, depending on neither: the policy's contract with the world.

- :mod:`dtpro_core.manifest` and :mod:`dtpro_core.bundle`: the exported bundle's format (the
  manifest schema) and its torch-free onnxruntime loader; training writes bundles, serving loads them.
- :mod:`dtpro_core.envs`: dataset id -> evaluation env (Maze2d, Gym-MuJoCo locomotion).
- :mod:`dtpro_core.observation`: a dict observation made flat by a layout of its keys, the one rule of
  the data, evaluation, the driver and the server (``--obs-keys``).
- :mod:`dtpro_core.scoring`: the normalized score.
- :mod:`dtpro_core.features` and :mod:`dtpro_core.rollout`: network units and the acting loop
  (one-step replanning), shared by evaluation and the server's reference behaviour.
- :mod:`dtpro_core.context_window`: the policy's context window (the ring of the last K steps and
  the one function that writes the model's inputs from it), for evaluation, both episode stores,
  micro-batching and int8 calibration.
- :mod:`dtpro_core.errors`: :class:`~dtpro_core.errors.UserError`, what the CLI prints as one line.
- :mod:`dtpro_core.revision`: the commit (``-dirty`` or not) that ledger rows, bundles and benchmark
  records carry.
- :mod:`dtpro_core.parent_death`: child processes that die with their parent (server workers, sweep
  trials).

Never imports ``training``, ``serving``, ``clients`` or ``dtpro_cli`` (tests/test_import_layers.py),
and never torch. Heavy optional dependencies (gymnasium, onnxruntime) are imported only by the
modules that need them, so ``import dtpro_core`` itself costs nothing.
"""
