"""Property-based fuzzing of the HTTP API from its own OpenAPI spec (schemathesis): no 5xx, ever.

A real server over loopback with an admin key (so requests get past auth into the handlers) and
one uploaded map; schemathesis generates requests for every documented operation.
"""
from __future__ import annotations

from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from service.config import Settings
from service.db.engine import default_database_url, migrate
from tests.support.api import TEST_ENV, client, route, upload
from tests.support.server import RunningServer


@pytest.fixture(scope="module")
def fuzzed_server(tmp_path_factory) -> Iterator[tuple[RunningServer, str]]:
    data = tmp_path_factory.mktemp("fuzz")
    with pytest.MonkeyPatch.context() as patch:
        for name, value in TEST_ENV.items():
            patch.setenv(name, value)
        patch.setenv("VPRLOC_JOBS_EMBEDDED", "0")  # no training jobs run from fuzzed requests
        url = default_database_url(data)
        migrate(url)
        with RunningServer(Settings(data_dir=data, database_url=url)) as server:
            upload(client(server), "route", route(8)[0])
            yield server, server.create_key("admin")


def fuzz_every_operation(server: RunningServer, key: str, headers: dict[str, str], examples: int) -> list[str]:
    """Run ``examples`` generated requests with ``headers`` against every operation of the spec (read with
    ``key``: the spec itself needs one); returns the failures.

    (schemathesis' own pytest integration, ``from_fixture``, does not run under pytest 9 yet, so the
    operations are driven through hypothesis here.)
    """
    from hypothesis import given

    schema = schemathesis.openapi.from_url(f"{server.http_url}/openapi.json",
                                           headers={"authorization": f"Bearer {key}"})  # the spec needs a key
    failures: list[str] = []
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12, [op.label for op in operations]
    for operation in operations:
        @given(case=operation.as_strategy())
        @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def check(case) -> None:
            response = case.call(base_url=server.http_url, headers=headers)
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:200]}")
            if not headers and not case.path.startswith("/api/v1/health/") and response.status_code not in (401, 404, 405, 422):
                failures.append(f"{case.method} {case.formatted_path} without a key: {response.status_code}")

        check()
    return failures


def test_no_server_errors(fuzzed_server):
    server, key = fuzzed_server
    failures = fuzz_every_operation(server, key, {"authorization": f"Bearer {key}"}, examples=30)
    assert failures == []


def test_no_server_errors_without_a_key(fuzzed_server):
    server, key = fuzzed_server
    assert fuzz_every_operation(server, key, {}, examples=5) == []
