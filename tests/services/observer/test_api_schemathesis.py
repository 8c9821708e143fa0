"""schemathesis against the observer's REST API: real uvicorn on 127.0.0.1, the schema from /openapi.json.

For every operation: schemathesis's coverage cases (boundaries, wrong types, unsupported methods,
unknown parameters) and MAX_EXAMPLES fuzzed cases per generation mode (positive; negative where the
operation has parameters to break), each sent over HTTP and checked by ``call_and_validate``:
no 5xx, only documented status codes, content types and response schemas, invalid data refused,
valid data accepted, and with a token, a request without it refused (schemathesis re-sends it
without the header).

schemathesis's own pytest loader (``schemathesis.pytest.from_fixture``) fails on pytest 9.2
(``Function._nodeid`` is gone), so the operations are driven with its Python API instead.
"""

from __future__ import annotations

import collections
import dataclasses

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode

from services.observer.api import TrajectoryLog, create_app
from services.observer.service import RestServer
from shared.messages import FusedState
from shared.processes import free_ports
from tests.helpers import example
from tests.services.observer.api_helpers import fake_health

TOKEN = "c2NoZW1hdGhlc2lzLXRva2VuLWZvci10ZXN0cw"
MAX_EXAMPLES = 50
OPERATIONS = {"GET /pose", "GET /trajectory", "GET /health"}
# The negative strategies filter a lot and the server is a real one: not a flaw of the test.
FUZZ = settings(
    max_examples=MAX_EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)


def _trajectory() -> TrajectoryLog:
    trajectory = TrajectoryLog()
    state = example(FusedState)
    for seq in range(5):
        trajectory.append(dataclasses.replace(state, seq=seq, stamp_ns=1_000_000_000 + seq * 50_000_000))
    return trajectory


def _fuzz(operation, mode: GenerationMode, cases, statuses) -> None:
    @given(case=operation.as_strategy(generation_mode=mode))
    @FUZZ
    def fuzz(case):
        cases[operation.label, mode.value] += 1
        statuses[mode.value, case.call_and_validate().status_code] += 1

    fuzz()


@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "token"])
def test_every_operation_keeps_to_its_openapi_schema(token, record_property):
    app = create_app(_trajectory(), fake_health, token=token)
    headers = {"Authorization": f"Bearer {token}"} if token else None
    cases: collections.Counter = collections.Counter()  # (operation, phase) -> cases sent
    statuses: collections.Counter = collections.Counter()  # (phase, status code) -> responses
    with RestServer(app, "127.0.0.1", free_ports(1)[0]) as server:
        schema = schemathesis.openapi.from_url(f"{server.address}/openapi.json")
        if headers:
            # The token goes on every request; schemathesis generates no Authorization of its own.
            schema.config.update(headers=headers)
            schema.config.generation.update(with_security_parameters=False)
        operations = [result.ok() for result in schema.get_all_operations()]
        assert {op.label for op in operations} == OPERATIONS
        for operation in operations:
            for case in schema.iter_coverage_cases(
                operation, generation_modes=list(GenerationMode), generation_config=schema.config.generation
            ):
                cases[operation.label, "coverage"] += 1
                statuses["coverage", case.call_and_validate(headers=headers).status_code] += 1
            for mode in GenerationMode:
                if mode is GenerationMode.NEGATIVE and not len(operation.query):
                    continue  # nothing to make invalid
                _fuzz(operation, mode, cases, statuses)

    total = sum(cases.values())
    record_property("schemathesis_cases", total)
    print(f"schemathesis ({'token' if token else 'open'}): {total} cases, {dict(cases)}, {dict(statuses)}")
    assert cases["GET /trajectory", "positive"] == cases["GET /trajectory", "negative"] == MAX_EXAMPLES
    assert all(cases[label, "coverage"] > 0 for label in OPERATIONS)
    # Every valid request got its data: the token, where there is one, was sent and taken.
    assert {code for (phase, code) in statuses if phase == "positive"} == {200}
    assert statuses["coverage", 200] > 0 and statuses["negative", 422] > 0
