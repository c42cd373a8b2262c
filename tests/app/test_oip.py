"""The Open Inference Protocol routes (/v2): metadata, JSON and binary tensors, the same answers
as POST /predict, errors, metrics, and tritonclient against a real uvicorn process."""

from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson
import pytest
from app_testlib import PLAZA_WINDOW, REPO, make_settings, metric_value, write_readout_model
from fastapi.testclient import TestClient

from app.main import create_app

TOL_M = 1e-4
STEP_S = 0.4
NP_TYPES = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"), "BOOL": np.dtype(np.bool_)}


@pytest.fixture(scope="module")
def oip_store(model_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic store plus ``ssp-cov``, a calibrated read-out model (covariances)."""
    store = tmp_path_factory.mktemp("oip_store") / "store"
    shutil.copytree(model_store, store)
    write_readout_model(store, "ssp-cov")
    return store


@pytest.fixture(scope="module")
def oc(oip_store: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(oip_store)), raise_server_exceptions=False) as c:
        yield c


@pytest.fixture
def make_oc(oip_store: Path) -> Iterator:
    clients: list[TestClient] = []

    def _make(**overrides: object) -> TestClient:
        overrides.setdefault("load_models", "ssp-all")
        c = TestClient(create_app(make_settings(oip_store, **overrides)),
                       raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield _make
    for c in clients:
        c.__exit__(None, None, None)


# -- request builders and an independent reading of the protocol ------------------------------

def scene_tensors() -> tuple[np.ndarray, np.ndarray]:
    """``positions [6, 8, 2]`` FP32 with NaN for unobserved steps and ``timestamps [6, 8]``:
    walkers, a short one, a single point, a gap inside, a track that ended two steps ago."""
    pos = np.full((6, 8, 2), np.nan, np.float32)
    k = np.arange(8)[:, None]
    pos[0] = np.array([5.0, 5.0]) + (k - 7) * np.array([0.3, 0.0])
    pos[1, 5:] = (np.array([12.0, 9.0]) + (k - 7) * np.array([0.2, -0.1]))[5:]
    pos[2, 7] = [4.0, 6.0]
    pos[3] = np.array([9.0, 3.0]) + (k - 7) * np.array([0.25, 0.15])
    pos[3, [3, 4, 6]] = np.nan  # gaps, one just before "now" (it sets the velocity)
    pos[4, :6] = (np.array([14.0, 12.0]) + (k - 7) * np.array([-0.3, 0.1]))[:6]
    pos[5] = np.array([8.0, 14.0]) + (k - 7) * np.array([0.2, 0.1])
    ts = 100.0 + 0.4 * np.arange(8)[None, :].repeat(6, 0)
    ts[5] = 100.0 + 0.3 * np.arange(8)  # another rate
    ts[1, 5:] = ts[1, 7] - np.array([0.2, 0.1, 0.0])  # 0.2 s of history: under one step
    return pos.round(4).astype(np.float32), ts


def predict_agents(pos: np.ndarray, ts: np.ndarray | None) -> list[dict]:
    """The POST /predict agents the docs say each row stands for."""
    agents = []
    for i in range(len(pos)):
        cols = np.nonzero(~np.isnan(pos[i, :, 0]))[0]
        a: dict = {"id": str(i), "positions": pos[i, cols].astype(np.float64).tolist()}
        if ts is not None:
            a["timestamps"] = ts[i, cols].tolist()
        elif cols[-1] - cols[0] + 1 != len(cols):
            a["timestamps"] = (cols * STEP_S).tolist()
        agents.append(a)
    return agents


def json_body(inputs: dict[str, tuple[str, np.ndarray]], **extra: object) -> dict:
    return {"inputs": [{"name": n, "datatype": d, "shape": list(a.shape),
                        "data": a.ravel().tolist()} for n, (d, a) in inputs.items()], **extra}


def binary_body(inputs: dict[str, tuple[str, np.ndarray]], **extra: object
                ) -> tuple[bytes, dict[str, str]]:
    """The binary tensor data extension written by hand from the spec."""
    specs, blobs = [], []
    for n, (d, a) in inputs.items():
        raw = np.ascontiguousarray(a, NP_TYPES[d])
        blob = raw.astype(np.uint8).tobytes() if d == "BOOL" else raw.tobytes()
        specs.append({"name": n, "datatype": d, "shape": list(a.shape),
                      "parameters": {"binary_data_size": len(blob)}})
        blobs.append(blob)
    head = orjson.dumps({"inputs": specs, **extra})
    return head + b"".join(blobs), {"Inference-Header-Content-Length": str(len(head)),
                                    "Content-Type": "application/octet-stream"}


def read_outputs(r) -> dict[str, np.ndarray]:
    """Outputs of an inference response, JSON or binary, read per the spec."""
    assert r.status_code == 200, r.text
    n = r.headers.get("inference-header-content-length")
    head = orjson.loads(r.content[:int(n)] if n else r.content)
    rest = r.content[int(n):] if n else b""
    off, out = 0, {}
    for o in head["outputs"]:
        dt = NP_TYPES[o["datatype"]]
        size = (o.get("parameters") or {}).get("binary_data_size")
        if size is None:
            arr = np.asarray(o["data"], dt)
        else:
            buf = rest[off:off + size]
            off += size
            arr = (np.frombuffer(buf, np.uint8) != 0) if o["datatype"] == "BOOL" else \
                np.frombuffer(buf, dt)
        assert arr.size == math.prod(o["shape"])
        out[o["name"]] = arr.reshape(o["shape"])
    assert off == len(rest)
    return out


def predict(client, agents: list[dict], model: str = "ssp-all", **scene: object) -> list[dict]:
    r = client.post("/predict", json={"model": model, "scenes": [{"agents": agents, **scene}]})
    assert r.status_code == 200, r.text
    return r.json()["scenes"][0]["agents"]


def assert_same(out: dict[str, np.ndarray], want: list[dict]) -> None:
    np.testing.assert_allclose(out["positions"], [a["positions"] for a in want], atol=TOL_M)
    np.testing.assert_allclose(out["confidence"], [a["confidence"] for a in want], atol=TOL_M)
    assert out["fallback"].tolist() == [a["source"] == "fallback" for a in want]
    if "covariance" in out:
        np.testing.assert_allclose(out["covariance"], [a["covariance"] for a in want],
                                   atol=1e-6)


# -- health and metadata ----------------------------------------------------------------------

def test_health_and_server_metadata(oc) -> None:
    assert oc.get("/v2/health/live").status_code == 200
    assert oc.get("/v2/health/ready").status_code == 200
    meta = oc.get("/v2").json()
    assert meta["name"] == "ssp-serve" and meta["version"] == oc.app.version
    assert "binary_tensor_data" in meta["extensions"]


def test_model_metadata_shapes(oc) -> None:
    m = oc.get("/v2/models/ssp-all").json()
    assert m["name"] == "ssp-all" and m["versions"] == ["0.0.1-test"]
    assert m["inputs"] == [{"name": "positions", "datatype": "FP32", "shape": [-1, 8, 2]},
                           {"name": "valid", "datatype": "BOOL", "shape": [-1, 8]},
                           {"name": "timestamps", "datatype": "FP64", "shape": [-1, 8]}]
    assert m["outputs"] == [{"name": "positions", "datatype": "FP32", "shape": [-1, 12, 2]},
                            {"name": "confidence", "datatype": "FP32", "shape": [-1, 12]},
                            {"name": "fallback", "datatype": "BOOL", "shape": [-1]}]
    cov = oc.get("/v2/models/ssp-cov").json()["outputs"]
    assert cov[-1] == {"name": "covariance", "datatype": "FP32", "shape": [-1, 12, 3]}
    # the version path segment: the model's version answers, another one is 404
    assert oc.get("/v2/models/ssp-all/versions/0.0.1-test").json() == m
    assert oc.get("/v2/models/ssp-all/ready").json() == {"name": "ssp-all", "ready": True}
    assert oc.get("/v2/models/ssp-all/versions/0.0.1-test/ready").status_code == 200
    r = oc.get("/v2/models/ssp-all/versions/7/ready")
    assert r.status_code == 404 and "'7'" in r.json()["error"]
    r = oc.get("/v2/models/nope")
    assert r.status_code == 404 and "unknown model 'nope'" in r.json()["error"]
    assert oc.get("/v2/models/nope/ready").status_code == 404


# -- the same answers as /predict -------------------------------------------------------------

def test_json_tensors_with_valid_give_the_predict_answer(oc) -> None:
    pos, _ = scene_tensors()
    valid = ~np.isnan(pos[..., 0])
    body = json_body({"positions": ("FP32", np.nan_to_num(pos)), "valid": ("BOOL", valid)},
                     id="req-1")
    r = oc.post("/v2/models/ssp-all/infer", json=body)
    assert r.headers["content-type"].startswith("application/json")
    assert "inference-header-content-length" not in r.headers
    head = r.json()
    assert head["model_name"] == "ssp-all" and head["id"] == "req-1"
    assert [o["name"] for o in head["outputs"]] == ["positions", "confidence", "fallback"]
    out = read_outputs(r)
    want = predict(oc, predict_agents(pos, None))
    assert_same(out, want)
    # the single point is a fallback, the walkers are not: both kinds are compared above
    assert out["fallback"].tolist() == [False, False, True, False, False, False]


def test_binary_tensors_with_nan_and_timestamps_give_the_predict_answer(oc) -> None:
    pos, ts = scene_tensors()
    body, headers = binary_body({"positions": ("FP32", pos), "timestamps": ("FP64", ts)},
                                parameters={"binary_data_output": True})
    r = oc.post("/v2/models/ssp-all/infer", content=body, headers=headers)
    assert r.headers["content-type"] == "application/octet-stream"
    out = read_outputs(r)
    assert out["positions"].dtype == np.float32 and out["fallback"].dtype == bool
    want = predict(oc, predict_agents(pos, ts))
    assert_same(out, want)
    # row 1's history spans 0.2 s (< one step): /predict's short-history fallback
    assert want[1]["source"] == "fallback" and out["fallback"][1]


def test_fallback_agents_of_a_model_that_loses_every_chain(oc) -> None:
    pos, _ = scene_tensors()
    body, headers = binary_body({"positions": ("FP32", pos)})  # outputs as JSON
    out = read_outputs(oc.post("/v2/models/ssp-lost/infer", content=body, headers=headers))
    want = predict(oc, predict_agents(pos, None), model="ssp-lost")
    assert all(a["source"] == "fallback" for a in want)
    assert_same(out, want)


def test_covariance_of_a_calibrated_model_and_requested_outputs(oc) -> None:
    pos, _ = scene_tensors()
    body, headers = binary_body({"positions": ("FP32", pos)}, outputs=[
        {"name": "covariance", "parameters": {"binary_data": True}},
        {"name": "fallback"}, {"name": "positions", "parameters": {"binary_data": False}}])
    r = oc.post("/v2/models/ssp-cov/infer", content=body, headers=headers)
    head = orjson.loads(r.content[:int(r.headers["inference-header-content-length"])])
    assert [o["name"] for o in head["outputs"]] == ["covariance", "fallback", "positions"]
    assert "data" in head["outputs"][1] and "data" in head["outputs"][2]
    out = read_outputs(r)
    assert out["covariance"].shape == (6, 12, 3)
    want = predict(oc, predict_agents(pos, None), model="ssp-cov")
    np.testing.assert_allclose(out["covariance"], [a["covariance"] for a in want], atol=1e-6)
    np.testing.assert_allclose(out["positions"], [a["positions"] for a in want], atol=TOL_M)
    assert out["fallback"].tolist() == [a["source"] == "fallback" for a in want]
    # models without a calibration have no covariance output
    r = oc.post("/v2/models/ssp-all/infer", json=json_body(
        {"positions": ("FP32", pos[[0]])}, outputs=[{"name": "covariance"}]))
    assert r.status_code == 400 and "unknown output 'covariance'" in r.json()["error"]


def test_scene_id_parameter_uses_the_bundle_as_predict_does(oc) -> None:
    x0, y0 = PLAZA_WINDOW.x0 + 10.0, PLAZA_WINDOW.y0 + 10.0  # inside the bundle's window
    pos = np.array([[[x0 + 0.3 * k, y0] for k in range(8)]], np.float32)
    body = json_body({"positions": ("FP32", pos)}, parameters={"scene_id": "plaza"})
    out = read_outputs(oc.post("/v2/models/ssp-sem/infer", json=body))
    want = predict(oc, predict_agents(pos, None), model="ssp-sem", scene_id="plaza")
    assert_same(out, want)
    without = read_outputs(oc.post("/v2/models/ssp-sem/infer",
                                   json=json_body({"positions": ("FP32", pos)})))
    assert np.abs(without["positions"] - out["positions"]).max() > 0.05  # the map mattered


# -- errors -----------------------------------------------------------------------------------

P1 = np.zeros((1, 8, 2), np.float32) + 3.0


def _pos(shape: list[int], n: int | None = None, datatype: str = "FP32") -> dict:
    return {"name": "positions", "datatype": datatype, "shape": shape,
            "data": [1.0] * (math.prod(shape) if n is None else n)}


BAD_JSON = [
    ({"inputs": [_pos([1, 8, 2], datatype="FP64")]}, "datatype FP64"),
    ({"inputs": [_pos([1, 8, 2], n=15)]}, "has 15 elements"),
    ({"inputs": [_pos([1, 9, 2])]}, "1 <= T <= 8"),
    ({"inputs": [_pos([1, 8, 3])]}, "[N, T, 2]"),
    ({"inputs": [_pos([0, 8, 2])]}, "0 agents"),
    ({"inputs": [_pos([1, 8, 2]), {"name": "valid", "datatype": "BOOL", "shape": [1, 7],
                                   "data": [True] * 7}]}, "'valid' has shape [1, 7]"),
    ({"inputs": [_pos([1, 8, 2]), {"name": "valid", "datatype": "BOOL", "shape": [1, 8],
                                   "data": [False] * 8}]}, "no observed step"),
    ({"inputs": [_pos([1, 8, 2]), {"name": "valid", "datatype": "BOOL", "shape": [1, 8],
                                   "data": [1] * 8}]}, "true/false"),
    ({"inputs": [_pos([1, 8, 2]), {"name": "timestamps", "datatype": "FP64",
                                   "shape": [1, 8], "data": [1.0] * 8}]},
     "strictly increasing"),
    ({"inputs": [{"name": "positions", "datatype": "FP32", "shape": [1, 1, 2],
                  "data": [2e5, 0.0]}]}, "beyond"),
    ({"inputs": [_pos([1, 8, 2]), {"name": "speed", "datatype": "FP32", "shape": [1],
                                   "data": [1.0]}]}, "unknown input 'speed'"),
    ({"inputs": [{"name": "valid", "datatype": "BOOL", "shape": [1, 8],
                  "data": [True] * 8}]}, "'positions' (FP32 [N, T, 2]) is required"),
    ({"inputs": [_pos([1, 8, 2]), _pos([1, 8, 2])]}, "more than once"),
    ({"inputs": [_pos([1, 8, 2])], "parameters": {"scene_id": "atlantis"}},
     "unknown scene 'atlantis'"),
    ({"inputs": [_pos([1, 8, 2])], "parameters": {"sequence_id": 3}},
     "unknown request parameter 'sequence_id'"),
    ({"inputs": [_pos([1, 8, 2])], "outputs": [{"name": "heading"}]}, "unknown output"),
    ({"inputs": []}, "non-empty list"),
    ({"inputs": [{"name": "positions", "datatype": "BYTES", "shape": [1], "data": ["a"]}]},
     "BYTES"),
]


@pytest.mark.parametrize(("body", "needle"), BAD_JSON, ids=[n for _, n in BAD_JSON])
def test_bad_json_requests_answer_400_naming_the_problem(oc, body: dict, needle: str) -> None:
    r = oc.post("/v2/models/ssp-all/infer", json=body)
    assert r.status_code == 400, r.text
    assert needle in r.json()["error"], r.json()


def test_bad_binary_requests_answer_400(oc) -> None:
    body, headers = binary_body({"positions": ("FP32", P1)})
    url = "/v2/models/ssp-all/infer"
    r = oc.post(url, content=body[:-4], headers=headers)  # a short tensor
    assert r.status_code == 400 and "binary_data_size" in r.json()["error"]
    r = oc.post(url, content=body + b"xx", headers=headers)  # trailing bytes
    assert r.status_code == 400 and "add up to" in r.json()["error"]
    r = oc.post(url, content=body, headers={"Inference-Header-Content-Length": "nine"})
    assert r.status_code == 400 and "not an integer" in r.json()["error"]
    r = oc.post(url, content=body)  # binary data without the header length
    assert r.status_code == 400
    head = orjson.dumps({"inputs": [{"name": "positions", "datatype": "FP32", "shape": [1, 8, 2],
                                     "parameters": {"binary_data_size": 60}}]})
    r = oc.post(url, content=head + bytes(60),
                headers={"Inference-Header-Content-Length": str(len(head))})
    assert r.status_code == 400 and "needs 64" in r.json()["error"]
    nan = P1.copy()
    nan[0, 3, 0] = np.nan  # x unknown, y known
    body, headers = binary_body({"positions": ("FP32", nan)})
    r = oc.post(url, content=body, headers=headers)
    assert r.status_code == 400 and "one coordinate NaN" in r.json()["error"]
    # JSON cannot carry NaN: the message says what to do instead
    r = oc.post(url, content=b'{"inputs": [{"name": "positions", "datatype": "FP32", '
                             b'"shape": [1, 1, 2], "data": [NaN, 1.0]}]}')
    assert r.status_code == 400 and "'valid'" in r.json()["error"]
    assert oc.post(url, json=json_body({"positions": ("FP32", P1)})).status_code == 200


def test_limits_and_availability_errors(make_oc) -> None:
    c = make_oc(max_agents_per_scene=3, max_windows_per_request=1, max_body_bytes=3000,
                queue_size=1, retry_after_s=2)
    url = "/v2/models/ssp-all/infer"
    four = np.zeros((4, 8, 2), np.float32)
    r = c.post(url, json=json_body({"positions": ("FP32", four)}))
    assert r.status_code == 400 and "1 to 3 per request" in r.json()["error"]
    spread = np.array([[[0.0, 0.0]], [[90.0, 0.0]]], np.float32)
    r = c.post(url, json=json_body({"positions": ("FP32", spread)}))
    assert r.status_code == 400 and "windows" in r.json()["error"]
    r = c.post(url, json=json_body({"positions": ("FP32", np.zeros((3, 8, 2), np.float32))},
                                   id="x" * 3000))
    assert r.status_code == 413 and "3000 bytes" in r.json()["error"]
    batcher = c.app.state.registry.get(None).batcher
    from ssp.contracts.predictor import WindowInput
    from ssp.core.geometry import Window

    with batcher.paused():
        held = batcher.submit([WindowInput(Window(0.0, 0.0), np.full((1, 8, 2), 5.0))])
        r = c.post(url, json=json_body({"positions": ("FP32", P1)}))
        assert r.status_code == 503 and r.headers["retry-after"] == "2"
        assert "retry" in r.json()["error"]
    held.result(timeout=30)
    assert c.post(url, json=json_body({"positions": ("FP32", P1)})).status_code == 200
    # Triton's timeout parameter (microseconds) shortens the wait: 504, the job dropped
    with batcher.paused():
        r = c.post(url, json=json_body({"positions": ("FP32", P1)},
                                       parameters={"timeout": 200_000}))
        assert r.status_code == 504 and "0.2 s" in r.json()["error"]
    r = c.post(url, json=json_body({"positions": ("FP32", P1)}, parameters={"timeout": -1}))
    assert r.status_code == 400 and "parameters.timeout" in r.json()["error"]
    bad = make_oc(default_model="ssp-missing")
    r = bad.get("/v2/health/ready")
    assert r.status_code == 503 and "ssp-missing" in r.json()["error"]
    assert "retry-after" in r.headers
    r = bad.post(url, json=json_body({"positions": ("FP32", P1)}))
    assert r.status_code == 503 and "not ready" in r.json()["error"]
    assert bad.get("/v2/models/ssp-all/ready").status_code == 503
    assert bad.get("/v2/health/live").status_code == 200


def test_v2_requests_are_counted_by_route_template(make_oc) -> None:
    c = make_oc()

    def value(name: str, **labels: str) -> float:
        return metric_value(c.get("/metrics").text, name, **labels)

    url = "/v2/models/ssp-all/infer"
    ok0 = value("ssp_requests_total", endpoint="/v2/models/{name}/infer", code="200")
    bad0 = value("ssp_requests_total", endpoint="/v2/models/{name}/infer", code="400")
    ver0 = value("ssp_requests_total", endpoint="/v2/models/{name}/versions/{version}/infer",
                 code="200")
    agents0 = value("ssp_predictions_total", source="model")
    fwd0 = value("ssp_stage_duration_seconds_count", stage="forward", agents="2-8")
    pos, _ = scene_tensors()
    body, headers = binary_body({"positions": ("FP32", pos)})
    assert c.post(url, content=body, headers=headers).status_code == 200
    assert c.post("/v2/models/ssp-all/versions/0.0.1-test/infer", content=body,
                  headers=headers).status_code == 200
    assert c.post(url, json={"inputs": []}).status_code == 400
    assert value("ssp_requests_total", endpoint="/v2/models/{name}/infer", code="200") == ok0 + 1
    assert value("ssp_requests_total", endpoint="/v2/models/{name}/infer",
                 code="400") == bad0 + 1
    assert value("ssp_requests_total", endpoint="/v2/models/{name}/versions/{version}/infer",
                 code="200") == ver0 + 1
    assert value("ssp_predictions_total", source="model") == agents0 + 2 * 5  # 1 fallback each
    assert value("ssp_stage_duration_seconds_count", stage="forward", agents="2-8") == fwd0 + 2
    c.get("/v2/models/ssp-all")
    assert value("ssp_requests_total", endpoint="/v2/models/{name}", code="200") >= 1


# -- tritonclient against a real uvicorn process ----------------------------------------------

@pytest.fixture(scope="module")
def server(oip_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """uvicorn on a socket this process bound to port 0 and hands over (``--fd``): no port
    is picked, released and re-bound."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    port = sock.getsockname()[1]
    env = {**os.environ, "SSP_MODEL_STORE": str(oip_store), "SSP_BACKGROUND_LOAD": "false",
           "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all,ssp-cov",
           "SSP_LOG_LEVEL": "warning"}
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    log = tmp_path_factory.mktemp("uvicorn") / "log.txt"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--fd", str(sock.fileno()),
             "--log-level", "warning"],
            cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT,
            pass_fds=(sock.fileno(),))
    sock.close()  # the child holds its own copy
    try:
        yield f"127.0.0.1:{port}", proc, log
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_ready(tc, proc, log: Path) -> None:
    for _ in range(600):
        assert proc.poll() is None, log.read_text()
        try:
            if tc.is_server_ready():
                return
        except Exception:  # still starting
            pass
        time.sleep(0.1)
    raise AssertionError(f"server not ready within 60 s: {log.read_text()}")


def test_tritonclient_gets_the_predict_trajectories_from_uvicorn(server) -> None:
    import httpx
    import tritonclient.http as th
    from tritonclient.utils import InferenceServerException

    url, proc, log = server
    tc = th.InferenceServerClient(url, connection_timeout=30, network_timeout=30)
    _wait_ready(tc, proc, log)
    assert tc.is_server_live() and tc.is_model_ready("ssp-all")
    assert not tc.is_model_ready("nope")
    assert "binary_tensor_data" in tc.get_server_metadata()["extensions"]
    meta = tc.get_model_metadata("ssp-cov")
    assert [o["name"] for o in meta["outputs"]][-1] == "covariance"
    pos, ts = scene_tensors()

    # binary in, binary out (tritonclient's default), with timestamps
    p = th.InferInput("positions", list(pos.shape), "FP32")
    p.set_data_from_numpy(pos)
    t = th.InferInput("timestamps", list(ts.shape), "FP64")
    t.set_data_from_numpy(ts)
    res = tc.infer("ssp-cov", [p, t], request_id="b1")
    assert res.get_response()["id"] == "b1"
    with httpx.Client(base_url=f"http://{url}", timeout=30) as http:
        want = http.post("/predict", json={"model": "ssp-cov", "scenes": [
            {"agents": predict_agents(pos, ts)}]}).json()["scenes"][0]["agents"]
        assert_same({n: res.as_numpy(n) for n in
                     ("positions", "confidence", "fallback", "covariance")}, want)

        # JSON in (NaN marked by 'valid'), JSON out, the model version in the path
        p = th.InferInput("positions", list(pos.shape), "FP32")
        p.set_data_from_numpy(np.nan_to_num(pos), binary_data=False)
        v = th.InferInput("valid", list(pos.shape[:2]), "BOOL")
        v.set_data_from_numpy(~np.isnan(pos[..., 0]), binary_data=False)
        outs = [th.InferRequestedOutput(n, binary_data=False)
                for n in ("positions", "confidence", "fallback")]
        res = tc.infer("ssp-all", [p, v], outputs=outs, model_version="0.0.1-test")
        assert all("data" in o for o in res.get_response()["outputs"])
        want = http.post("/predict", json={"model": "ssp-all", "scenes": [
            {"agents": predict_agents(pos, None)}]}).json()["scenes"][0]["agents"]
        assert_same({n: res.as_numpy(n) for n in ("positions", "confidence", "fallback")},
                    want)

    # errors reach the client as InferenceServerException with the server's message
    bad = th.InferInput("positions", [1, 9, 2], "FP32")
    bad.set_data_from_numpy(np.zeros((1, 9, 2), np.float32))
    with pytest.raises(InferenceServerException) as e:
        tc.infer("ssp-all", [bad])
    assert e.value.status() == "400" and "1 <= T <= 8" in e.value.message()
    with pytest.raises(InferenceServerException) as e:
        tc.infer("nope", [p])
    assert e.value.status() == "404"
    tc.close()
