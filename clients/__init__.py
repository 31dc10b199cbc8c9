"""Client-side tooling that runs against a policy server, outside the server runtime.

- :mod:`clients.driver`: gymnasium episodes through the HTTP API (``dtpro drive``);
- :mod:`clients.loadtest`: the load generator, its statistics and plots (``dtpro loadtest``).

These use the server's Python client (:mod:`serving.client`) and :mod:`dtpro_core` (the evaluation
envs, the normalized score), never :mod:`training`; the server itself never imports them.
"""
