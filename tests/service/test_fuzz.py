"""Property-based API fuzzing with schemathesis against the served ``/openapi.json``.

Bounded: few examples per operation, small limits so that any valid plan is quick.
Checks: no 5xx, documented status codes, content types, headers and bodies conforming to
the schema.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from kdqp.service.app import create_app
from kdqp.service.settings import Settings
from kdqp.service.testing import ServerProcess, serve

pytestmark = pytest.mark.slow

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    env = {"KDQP_MAX_SAMPLES": "300", "KDQP_MAX_WAYPOINTS": "200", "KDQP_MAX_JOINTS": "10",
           "KDQP_MAX_ROBOTS": "3", "KDQP_PLAN_TIMEOUT_S": "60", "KDQP_QUEUE_SIZE": "16",
           "KDQP_LOG_LEVEL": "warning"}
    with serve(env, workers=2) as srv:
        yield srv


# The schema is built at collection time from the same app the server runs (the lazy
# fixture loader of schemathesis does not work with this pytest); the test below checks
# that the server serves exactly this document.
DOCUMENT = create_app(Settings()).openapi()
schema = schemathesis.openapi.from_dict(DOCUMENT)


def test_served_document_is_the_fuzzed_one(server: ServerProcess) -> None:
    assert httpx.get(f"{server.url}/openapi.json").json() == DOCUMENT


@schema.parametrize()
@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_api_conforms(case: Any, server: ServerProcess) -> None:
    case.call_and_validate(base_url=server.url, checks=CHECKS, timeout=60)
