"""Mixed traffic through the real service and its batchers (hypothesis): concurrent requests of
1-4 scenes x 1-300 agents (JSON /predict, some with only some outputs; a quarter as one-scene
infers over binary /v2 or gRPC), 1-8 points, timestamps with gaps and other rates, standing
agents, scene ids of the store's bundles or none, over the three model kinds the store ships
(agent read-out, the paper's fields, Social-LSTM).

Every request of an example is held in its model's queue until all are in, so they share
batches; then every agent must be answered (model, or fallback with its reason; finite, within
walking reach), and every scene's answer must equal the same request's answer sent alone.
"""

from __future__ import annotations

import json
import math
import socket
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from app_testlib import make_settings
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.limits import MAX_MODE_ROWS, MAX_SPEED_M_S
from app.main import create_app

STORE = Path(__file__).resolve().parents[2] / "model_store"
MODELS = ["ssp-all", "ssp-i4-eth", "slstm-all"]  # read-out, fields (+ semantics), Social-LSTM
SCENE_IDS = ["eth", "hotel", "students", "zara"]
TOL_M = 1e-4
V2 = "_binary_v2"  # marks a generated body to be sent as an infer: "http" (binary /v2) or "grpc"
ROUND_M = 1e-4  # the answer's positions are rounded to 0.1 mm: one step may flip
# Confidences and covariances: the float32 network's outputs over batches of other sizes and
# compositions. The field models' confidence (the association field's value, printed to 4
# decimals) moved by up to 2e-4 here; the read-out's once by 8e-4 at one step of one agent (a
# full-suite run, not reproduced alone, where batched outputs agree to 1e-6), so these bounds
# are looser than the positions' 1e-4 m, which is the contract.
TOL_CONFIDENCE = 2e-3
TOL_COV_REL = 1e-2
TOL_COV = 1e-6  # m^2, absolute, beside TOL_COV_REL


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    with socket.socket() as sock:  # gRPC served by the same app, in the client's event loop
        sock.bind(("127.0.0.1", 0))
        grpc_port = sock.getsockname()[1]
    s = make_settings(STORE, load_models=",".join(MODELS), max_agents_per_request=4096,
                      grpc_port=grpc_port)
    with TestClient(create_app(s), raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def max_modes(client: TestClient) -> dict[str, int]:
    """Per model, the most modes it answers (0: none)."""
    return {m["name"]: int(m.get("max_modes") or 0)
            for m in client.get("/v1/models").json()["models"]}


@pytest.fixture(scope="module")
def centres(client: TestClient) -> dict[str, tuple[float, float]]:
    """The centre of each scene bundle's window (metres)."""
    out = {}
    for sid in SCENE_IDS:
        w = client.get(f"/v1/scenes/{sid}").json()["window"]
        half = w["spec"]["size"] * w["spec"]["resolution"] / 2
        out[sid] = (w["x0"] + half, w["y0"] + half)
    return out


@st.composite
def agents(draw: st.DrawFn, n: int, centre: tuple[float, float], seed: int) -> list[dict]:
    """``n`` agents around ``centre``: 1-8 points each, walking or standing, some with
    timestamps (0.4 s, other rates, gaps)."""
    rng = np.random.default_rng(seed)
    points = draw(st.lists(st.integers(1, 8), min_size=n, max_size=n))
    timing = draw(st.sampled_from(["none", "grid", "gaps", "rate"]))
    out = []
    for j, m in enumerate(points):
        speed = 0.0 if rng.random() < 0.15 else rng.uniform(0.3, 2.0)
        heading = rng.uniform(0, 2 * math.pi)
        dt = {"rate": rng.choice([0.1, 0.2, 0.5, 1 / 30])}.get(timing, 0.4)
        steps = np.arange(m, dtype=float)
        if timing == "gaps" and m > 2:
            steps[1:] += np.cumsum(rng.random(m - 1) < 0.3)  # a missing step now and then
        t = steps * dt
        start = np.asarray(centre) + rng.uniform(-11.0, 11.0, 2)
        xy = start + speed * t[:, None] * [math.cos(heading), math.sin(heading)]
        a: dict[str, Any] = {"id": f"a{j}", "positions": np.round(xy, 3).tolist()}
        if timing != "none":
            a["timestamps"] = np.round(100.0 + t, 4).tolist()
        out.append(a)
    return out


@st.composite
def requests(draw: st.DrawFn, centres: dict[str, tuple[float, float]],
             max_modes: dict[str, int] | None = None) -> dict:
    """A /predict body; for a model with modes, half the time with ``"modes": K`` (K x
    agents within the service's cap); a third of the bodies with ``outputs``."""
    model = draw(st.sampled_from(MODELS))
    scenes = []
    for _ in range(draw(st.integers(1, 4))):
        sid = draw(st.sampled_from([None, *SCENE_IDS]))
        n = draw(st.one_of(st.integers(1, 8), st.integers(1, 300)))
        centre = centres[sid] if sid else (draw(st.floats(-200, 200)), draw(st.floats(-200, 200)))
        scene: dict[str, Any] = {"agents": draw(agents(n, centre, draw(st.integers(0, 2**31))))}
        if sid:
            scene["scene_id"] = sid
        scenes.append(scene)
    body: dict[str, Any] = {"model": model, "scenes": scenes}
    k_max = (max_modes or {}).get(model, 0)
    agents_n = sum(len(sc["agents"]) for sc in scenes)
    if k_max and draw(st.booleans()):
        body["modes"] = draw(st.integers(1, max(1, min(k_max, MAX_MODE_ROWS // agents_n))))
    if draw(st.integers(0, 2)) == 0:  # a third ask for some outputs only, in any order
        body["outputs"] = draw(st.permutations(["positions", *draw(st.lists(
            st.sampled_from(["confidence", "covariance"]), unique=True))]))
    if draw(st.integers(0, 3)) == 0:  # a quarter as one infer of the first scene: binary
        # /v2 over HTTP or ModelInfer over gRPC (raw tensors), into the same batches
        body = {"model": model, "scenes": scenes[:1], V2: draw(st.sampled_from(["http",
                                                                                "grpc"]))}
    return body


def v2_request(body: dict) -> tuple[str, bytes, dict[str, str]]:
    """The binary ``/v2`` form of a one-scene body: positions FP32 ``[N, 8, 2]``, NaN before
    a short track (timestamps left out), ``scene_id`` as a parameter, JSON outputs."""
    (scene,) = body["scenes"]
    pos = np.full((len(scene["agents"]), 8, 2), np.nan, "<f4")
    for i, a in enumerate(scene["agents"]):
        p = np.asarray(a["positions"][-8:], "<f4")
        pos[i, 8 - len(p):] = p
    blob = pos.tobytes()
    params: dict[str, Any] = {"binary_data_output": False}
    if scene.get("scene_id"):
        params["scene_id"] = scene["scene_id"]
    head = json.dumps({"inputs": [{"name": "positions", "datatype": "FP32",
                                   "shape": list(pos.shape),
                                   "parameters": {"binary_data_size": len(blob)}}],
                       "parameters": params}).encode()
    return (f"/v2/models/{body['model']}/infer", head + blob,
            {"content-type": "application/octet-stream",
             "Inference-Header-Content-Length": str(len(head))})


class GrpcAnswer:
    """A ``ModelInfer`` result in the shape of a ``/v2`` JSON answer (``outputs``)."""

    status_code = 200
    text = ""

    def __init__(self, result: Any) -> None:
        self.arrays = {o.name: result.as_numpy(o.name) for o in result.get_response().outputs}

    def json(self) -> dict:
        return {"outputs": [{"name": k, "shape": list(a.shape), "data": a.ravel().tolist()}
                            for k, a in self.arrays.items()]}


def grpc_infer(client: TestClient, body: dict) -> GrpcAnswer:
    """The body's one scene as ``ModelInfer`` (tritonclient.grpc, a channel of its own):
    positions FP32 ``[N, 8, 2]`` as raw input contents, ``scene_id`` as a parameter."""
    import tritonclient.grpc as tg

    (scene,) = body["scenes"]
    pos = np.full((len(scene["agents"]), 8, 2), np.nan, np.float32)
    for i, a in enumerate(scene["agents"]):
        p = np.asarray(a["positions"][-8:], np.float32)
        pos[i, 8 - len(p):] = p
    tensor = tg.InferInput("positions", list(pos.shape), "FP32")
    tensor.set_data_from_numpy(pos)
    params = {"scene_id": scene["scene_id"]} if scene.get("scene_id") else None
    target = f"127.0.0.1:{client.app.state.settings.grpc_port}"
    with tg.InferenceServerClient(target) as c:
        return GrpcAnswer(c.infer(body["model"], [tensor], parameters=params,
                                  client_timeout=120))


def send(client: TestClient, body: dict) -> Any:
    """``POST /predict``, or the binary ``/v2`` or gRPC infer of a body marked for it."""
    if body.get(V2) == "grpc":
        return grpc_infer(client, body)
    if body.get(V2):
        url, data, headers = v2_request(body)
        return client.post(url, content=data, headers=headers)
    return client.post("/predict", json=body)


def v2_outputs(answer: dict) -> dict[str, np.ndarray]:
    return {o["name"]: np.asarray(o["data"]).reshape(o["shape"]) for o in answer["outputs"]}


def post_all_at_once(client: TestClient, bodies: list[dict]) -> list[Any]:
    """POST every body concurrently while the batchers are held, release them once every job
    is queued (so they share batches), and return the responses."""
    registry = client.app.state.registry
    batchers = [registry.get(m).batcher for m in MODELS]
    with ExitStack() as held, ThreadPoolExecutor(len(bodies)) as pool:
        for b in batchers:
            held.enter_context(b.paused())
        futs = [pool.submit(send, client, body) for body in bodies]
        deadline = time.monotonic() + 60
        while sum(b.depth for b in batchers) < len(bodies) and time.monotonic() < deadline:
            if any(f.done() for f in futs):  # refused before the queue: no need to wait
                break
            time.sleep(0.005)
        held.close()  # release
        return [f.result(timeout=120) for f in futs]


def assert_every_agent_answered(body: dict, answer: dict) -> None:
    """One answer per agent, in order; model or fallback with a reason; finite positions within
    MAX_SPEED_M_S of the agent's last position."""
    step_s = answer["model"]["step_s"]
    asked = body.get("outputs") or ["positions", "confidence", "covariance"]
    keys = {"id", "source", "reason", *asked} | ({"modes"} if body.get("modes") else set())
    for scene_in, scene_out in zip(body["scenes"], answer["scenes"], strict=True):
        assert [a["id"] for a in scene_out["agents"]] == [a["id"] for a in scene_in["agents"]]
        for a_in, a_out in zip(scene_in["agents"], scene_out["agents"], strict=True):
            assert a_out["source"] in ("model", "fallback")
            assert set(a_out) - {"warnings"} == keys
            assert (a_out["reason"] is not None) == (a_out["source"] == "fallback")
            pos = np.asarray(a_out["positions"])
            assert pos.shape == (answer["model"]["pred_steps"], 2)
            assert np.isfinite(pos).all()
            reach = np.linalg.norm(pos - a_in["positions"][-1], axis=1)
            k = np.arange(1, len(pos) + 1)
            assert (reach <= k * step_s * MAX_SPEED_M_S + 1e-6).all()


def assert_same_scenes(got: dict, alone: dict) -> None:
    for sg, sa in zip(got["scenes"], alone["scenes"], strict=True):
        assert sg["windows"] == sa["windows"]
        for ag, aa in zip(sg["agents"], sa["agents"], strict=True):
            assert (ag["id"], ag["source"], ag["reason"]) == (aa["id"], aa["source"], aa["reason"])
            np.testing.assert_allclose(ag["positions"], aa["positions"], atol=TOL_M + ROUND_M,
                                       rtol=0)
            assert set(ag) == set(aa)
            if "confidence" in aa:
                np.testing.assert_allclose(ag["confidence"], aa["confidence"],
                                           atol=TOL_CONFIDENCE, rtol=0)
            assert ("modes" in ag) == ("modes" in aa)
            for mg, ma in zip(ag.get("modes", []), aa.get("modes", []), strict=True):
                np.testing.assert_allclose(mg["probability"], ma["probability"], atol=2e-3)
                np.testing.assert_allclose(mg["positions"], ma["positions"],
                                           atol=TOL_M + ROUND_M, rtol=0)
            if aa.get("covariance") is None:
                assert ag.get("covariance") is None
            else:
                want = np.asarray(aa["covariance"])  # off-diagonals: relative to the variances
                np.testing.assert_allclose(ag["covariance"], want, rtol=0,
                                           atol=TOL_COV + TOL_COV_REL * np.abs(want).max())


def check_mixed(client: TestClient, bodies: list[dict]) -> None:
    responses = post_all_at_once(client, bodies)
    for body, r in zip(bodies, responses, strict=True):
        assert r.status_code == 200, r.text[:500]
        if body.get(V2):
            got = v2_outputs(r.json())
            n = len(body["scenes"][0]["agents"])
            assert got["positions"].shape == (n, 12, 2) and np.isfinite(got["positions"]).all()
        else:
            assert_every_agent_answered(body, r.json())
    for body, r in zip(bodies, responses, strict=True):
        alone = send(client, body)
        assert alone.status_code == 200
        if body.get(V2):  # float32 answers: 1e-4 m and one float32 step at these coordinates
            got, want = v2_outputs(r.json()), v2_outputs(alone.json())
            np.testing.assert_allclose(got["positions"], want["positions"], atol=TOL_M + 5e-5,
                                       rtol=0)
            np.testing.assert_array_equal(got["fallback"], want["fallback"])
        else:
            assert_same_scenes(r.json(), alone.json())


def _walker(i: int, x: float, y: float, n: int = 8) -> dict:
    return {"id": f"w{i}", "positions": [[x + 0.5 * k, y + 0.1 * i] for k in range(n)]}


# Kept example: the first failure (scenes of 2 and 3 agents in one request and next to a
# 1-agent request on the same read-out model, and a one-point agent).
KEPT = [{"model": "ssp-all", "scenes": [
            {"agents": [_walker(0, 1.0, 2.0), _walker(1, 3.0, 4.0)]},
            {"agents": [_walker(0, 9.0, 2.0), _walker(1, 5.0, 5.0), _walker(2, 7.0, 1.0, n=1)]}]},
        {"model": "ssp-all", "scenes": [{"agents": [_walker(0, -4.0, 0.0)]}]},
        {"model": "ssp-i4-eth", "scenes": [{"agents": [_walker(0, 0.0, 0.0)]},
                                           {"agents": [_walker(i, 2.0, 1.0) for i in range(5)]}]},
        {"model": "slstm-all", "scenes": [{"agents": [_walker(i, 2.0, 1.0) for i in range(4)]},
                                          {"agents": [_walker(0, 0.0, 0.0, n=3)]}]}]


def test_requests_of_different_crowds_in_one_batch_answer_as_alone(client) -> None:
    check_mixed(client, KEPT)


@settings(max_examples=25, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_random_mixed_traffic_every_agent_answered_and_as_alone(client, centres, max_modes,
                                                                data) -> None:
    bodies = data.draw(st.lists(requests(centres, max_modes), min_size=2, max_size=5))
    check_mixed(client, bodies)


def test_an_empty_scene_is_refused_naming_its_field(client) -> None:
    r = client.post("/predict", json={"scenes": [{"agents": [_walker(0, 0, 0)]},
                                                 {"agents": []}]})
    assert r.status_code == 422
    locs = [e["loc"] for e in r.json()["detail"]]
    assert ["body", "scenes", 1, "agents"] in locs
