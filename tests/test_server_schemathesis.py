"""Schemathesis against a real server on loopback, from its own OpenAPI schema (docs/deployment.md, "Schemathesis run").

Two bounded runs, each with every default check of schemathesis (no 5xx, status codes, content
types, headers and bodies as the schema declares them, refused schema-invalid data, 405 with
``Allow`` for methods a path does not have, ...):

- per operation: a few generated requests for each operation;
- stateful: scenarios that follow the schema's links (create -> step / status / end), which is how
  a schema-driven client reaches successful steps; the test asserts that it did.

Bounded for CI (2 cores): few examples, short scenarios, a per-example deadline; it takes a few tens
of seconds. Counts are printed (``-s``) and quoted in docs/deployment.md.
"""

from __future__ import annotations

from collections import Counter
from datetime import timedelta

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is a dev tool (pip install -e '.[dev]')")
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402

COUNTS: Counter = Counter()
_SETTINGS = {"deadline": timedelta(seconds=10), "suppress_health_check": list(HealthCheck), "derandomize": True,
             "phases": [Phase.explicit, Phase.generate], "database": None}


def _integral_steps_as_integers(case) -> None:
    """JSON Schema's "integer" admits 30.0; the server refuses a step written with a fraction or exponent
    (strict fields: no coercion), which no JSON schema can state. Send such a generated step as the integer."""
    body = case.body
    if isinstance(body, dict) and isinstance(body.get("step"), float) and body["step"].is_integer():
        body["step"] = int(body["step"])


@pytest.fixture(scope="module")
def api_schema(live_server_factory, models_dir):
    # a server of its own: the runs create episodes, and a cap reached would be a 503
    srv = live_server_factory(models_dir=models_dir, default_model="dtpro-smoke", max_episodes=4096)
    return schemathesis.openapi.from_url(f"{srv.url}/openapi.json")


def test_every_operation_conforms_to_its_schema(api_schema):
    # one Hypothesis run per operation, as schema.parametrize() would make (its lazy-fixture form does
    # not run under this pytest), each bounded by max_examples
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 8
    for operation in operations:
        @settings(max_examples=50, **_SETTINGS)
        @given(case=operation.as_strategy())
        def run(case) -> None:
            _integral_steps_as_integers(case)
            response = case.call_and_validate()
            COUNTS[f"{case.method} {case.path} {response.status_code}"] += 1

        run()


def test_stateful_scenarios_conform_and_reach_successful_steps(api_schema):
    base = api_schema.as_state_machine()

    class Machine(base):  # type: ignore[misc, valid-type]
        def before_call(self, case) -> None:
            _integral_steps_as_integers(case)

        def after_call(self, response, case) -> None:
            super().after_call(response, case)
            COUNTS[f"stateful {case.method} {case.path} {response.status_code}"] += 1

    Machine.run(settings=settings(max_examples=150, stateful_step_count=10, **_SETTINGS))
    steps_ok = COUNTS["stateful POST /v1/episodes/{episode_id}/step 200"]
    total = sum(COUNTS.values())
    print(f"\nschemathesis: {total} requests; by operation and status: {dict(sorted(COUNTS.items()))}")
    assert steps_ok > 0, dict(COUNTS)
    assert not [k for k in COUNTS if k.rsplit(" ", 1)[1].startswith("5")], dict(COUNTS)
