"""/docs works for a newcomer: every request example of the OpenAPI document answers 200 from
the shipped models when sent as it is ("Try it out"), and no description points at a file of
this repository that a user of the service cannot open."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from app_testlib import REPO, make_settings
from fastapi.testclient import TestClient

from app.main import create_app

# a path of the repository (docs/service.md, app/limits.py) or a Python module (app.limits)
REPO_PATH = re.compile(r"\b[\w/.-]+\.(?:md|py)\b|\bdocs/|\b(?:app|ssp|tests)\.[a-z_]+\.")


@pytest.fixture(scope="module")
def shipped() -> Iterator[TestClient]:
    settings = make_settings(REPO / "model_store", load_models="ssp-all")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _request_examples(spec: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """``(path, where, body)`` for every JSON request example: the media type's ``example``
    and ``examples``, and the ``examples`` of the schema it refers to."""
    comps = spec["components"]["schemas"]
    out = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            media = op.get("requestBody", {}).get("content", {}).get("application/json", {})
            if "example" in media:
                out.append((path, f"{method} example", media["example"]))
            for name, ex in media.get("examples", {}).items():
                out.append((path, f"{method} examples.{name}", ex["value"]))
            ref = media.get("schema", {}).get("$ref", "")
            for k, ex in enumerate(comps.get(ref.rsplit("/", 1)[-1], {}).get("examples", [])):
                out.append((path, f"{method} schema examples[{k}]", ex))
    return out


def test_every_request_example_answers_200(shipped: TestClient) -> None:
    spec = shipped.get("/openapi.json").json()
    examples = _request_examples(spec)
    assert {p for p, _, _ in examples} >= {"/predict", "/v2/models/{name}/infer"}
    assert sum(p == "/predict" for p, _, _ in examples) >= 3
    version = shipped.get("/v1/models/ssp-all").json()["version"]
    for path, where, body in examples:
        url = path.replace("{name}", "ssp-all").replace("{version}", version)
        r = shipped.post(url, json=body)
        assert r.status_code == 200, f"{path} {where}: {r.status_code} {r.text[:300]}"


def test_the_predict_example_is_not_the_generated_null_pair(shipped: TestClient) -> None:
    """Swagger UI shows the media type's examples: without them it made up
    ``"positions": [[null, null]]``, which can only answer 422."""
    spec = shipped.get("/openapi.json").json()
    media = spec["paths"]["/predict"]["post"]["requestBody"]["content"]["application/json"]
    assert media.get("examples"), "no request examples: Swagger UI generates an invalid body"


def test_descriptions_stand_alone(shipped: TestClient) -> None:
    spec = shipped.get("/openapi.json").json()
    found = []

    def walk(o: Any, where: str) -> None:
        if isinstance(o, dict):
            for k, v in o.items():
                if k in ("description", "summary", "title") and isinstance(v, str):
                    found.extend(f"{where}: {m!r}" for m in REPO_PATH.findall(v))
                walk(v, f"{where}/{k}")
        elif isinstance(o, list):
            for i, v in enumerate(o):
                walk(v, f"{where}/{i}")

    walk(spec, "")
    assert not found, "descriptions point into the repository: " + "; ".join(found)


def test_the_description_gives_this_services_limits(model_store) -> None:
    app = create_app(make_settings(model_store, max_body_bytes=12345, max_scenes=7))
    text = " ".join(app.description.split())
    assert "a body of at most 12345 bytes" in text and "7 scenes per request" in text
