"""Property-based fuzzing of the control API from its own OpenAPI document: never a 500.

schemathesis generates requests for every operation (valid and invalid bodies, odd ids) and
checks each response against the document; the calls carry the token, so they reach the
handlers rather than stopping at 401.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    response_schema_conformance,
    status_code_conformance,
)

from rune_master.control.api import control_app
from rune_master.control.testbed import Testbed
from rune_master.site.containers import DockerRuntime

pytestmark = [pytest.mark.docker]

TOKEN = "fuzz-token"


def _app():
    import docker

    testbed = Testbed(DockerRuntime(docker.from_env()), "0.1.0", "/tmp/rune-fuzz/results",
                      "/tmp/rune-fuzz/compose")
    return control_app(testbed, TOKEN)


schema = schemathesis.openapi.from_asgi("/openapi.json", _app())


@schema.parametrize()
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
def test_control_api_never_fails_with_a_server_error(case):
    # Not every default check: Starlette's 405 lists one route's methods in Allow when two
    # routes share a path (GET and POST /v1/experiments), a framework detail, not this API's.
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"},
                           checks=[not_a_server_error, status_code_conformance,
                                   response_schema_conformance])
