"""schemathesis against a running ``python -m app``: every ``/predict`` and ``/v2`` operation of
the service's own OpenAPI document, with generated valid and invalid requests. No answer may be
a server error, and every answer must conform to the document (status codes, content types,
headers, bodies); bodies the schema refuses must be refused.

Left out, on purpose: ``positive_data_acceptance`` (every schema-valid body answered 2xx). The
service refuses some bodies the schema cannot describe, by design and with a 422 naming the
agent: tracks faster than ``MAX_SPEED_M_S`` between observed points, or agents spread over more
windows than ``SSP_MAX_WINDOWS_PER_REQUEST`` allows (docs/service.md, "Limits").

``FUZZ_EXAMPLES`` (default 40) sets the examples per operation; the run is derandomized, so CI
sees the same cases every time.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
from app_testlib import start_python_m_app, stop_server
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import positive_data_acceptance

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "40"))


@pytest.fixture(scope="module")
def base_url(model_store: Path) -> Iterator[str]:
    env = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
           "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all", "SSP_LOG_LEVEL": "warning",
           "SSP_ACCESS_LOG": "false", "SSP_WORKERS": "1"}
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    proc, port = start_python_m_app(env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, "the service exited"
            time.sleep(0.1)
        yield base
    finally:
        stop_server(proc)


@pytest.fixture(scope="module")
def service_schema(base_url: str):
    """The service's own OpenAPI document, as it serves it."""
    return schemathesis.openapi.from_url(base_url + "/openapi.json")


FUZZED = r"^/(predict|v2)"  # every /predict and /v2 operation


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                         ids=["valid", "invalid"])
def test_no_server_error_and_every_answer_conforms(service_schema, base_url: str, mode) -> None:
    """Each operation in turn, as its own hypothesis run (schemathesis's Python API: its pytest
    plugin does not run on this pytest)."""
    operations = [r.ok() for r in service_schema.include(path_regex=FUZZED).get_all_operations()]
    assert len(operations) >= 9, [op.label for op in operations]  # /predict + the /v2 routes
    if mode is GenerationMode.NEGATIVE:
        # Bodies the schema refuses exist for /predict only: the /v2 routes have no body or,
        # for infer, a body of any JSON or bytes (its rules are the protocol's, checked by the
        # route: tests/app/test_oip.py), which the valid run already sends at random.
        operations = [op for op in operations if op.path == "/predict"]
        assert len(operations) == 1
    for op in operations:

        @settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(generation_mode=mode))
        def run(case) -> None:
            case.call_and_validate(base_url=base_url, excluded_checks=[positive_data_acceptance],
                                   timeout=60)

        run()
