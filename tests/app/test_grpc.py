"""The Open Inference Protocol over gRPC against a real ``python -m app``, with Triton's own
client (tritonclient.grpc): health, metadata, the same trajectories as ``POST /predict``, every
error code with the HTTP route's message, API keys as metadata, concurrent channels, and every
worker of ``SSP_WORKERS=2`` serving."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
from app_testlib import agent, start_python_m_app, stop_server
from prometheus_client.mmap_dict import MmapedDict
from tritonclient.utils import InferenceServerException

from app.auth import key_digest

AGENTS = [agent("a", (5.0, 3.0)), agent("b", (7.0, 4.0), vel=(0.0, 0.4)),
          agent("c", (9.0, 9.0), n=1)]
KEY = "k-grpc-5e1f"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(model_store: Path, tmp: Path, **env: str) -> tuple[subprocess.Popen, str, str]:
    gport = free_port()
    full = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
            "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all", "SSP_LOG_LEVEL": "warning",
            "SSP_GRPC_PORT": str(gport), "SSP_WORKERS": "1", **env}
    full.pop("PROMETHEUS_MULTIPROC_DIR", None)
    if "PROMETHEUS_MULTIPROC_DIR" in env:
        full["PROMETHEUS_MULTIPROC_DIR"] = env["PROMETHEUS_MULTIPROC_DIR"]
    log = open(tmp / "server.log", "w")  # noqa: SIM115 (closed by the process's end)
    proc, port = start_python_m_app(full, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        assert proc.poll() is None, (tmp / "server.log").read_text()[-2000:]
        try:
            if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    return proc, base, f"127.0.0.1:{gport}"


@pytest.fixture(scope="module")
def server(model_store: Path, tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[tuple[str, str]]:
    tmp = tmp_path_factory.mktemp("grpc")
    proc, base, target = start(model_store, tmp)
    try:
        yield base, target
    finally:
        stop_server(proc)


def tensors(agents: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``positions [N, 8, 2]`` FP32 (NaN before a short track) and ``valid [N, 8]``."""
    pos = np.full((len(agents), 8, 2), np.nan, np.float32)
    for i, a in enumerate(agents):
        p = np.asarray(a["positions"], np.float32)
        pos[i, 8 - len(p):] = p
    return pos, np.isfinite(pos).all(-1)


def infer_inputs(pos: np.ndarray, valid: np.ndarray | None = None) -> list:
    p = tg.InferInput("positions", list(pos.shape), "FP32")
    p.set_data_from_numpy(pos)
    out = [p]
    if valid is not None:
        v = tg.InferInput("valid", list(valid.shape), "BOOL")
        v.set_data_from_numpy(valid)
        out.append(v)
    return out


def test_health_and_metadata(server) -> None:
    _, target = server
    c = tg.InferenceServerClient(target)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready("ssp-all")
    meta = c.get_server_metadata(as_json=True)
    assert meta["name"] == "ssp-serve" and "binary_tensor_data" in meta["extensions"]
    http = httpx.get(server[0] + "/v2/models/ssp-all", timeout=10).json()
    m = c.get_model_metadata("ssp-all", as_json=True)
    assert m["name"] == http["name"] and m["versions"] == http["versions"]
    assert [(t["name"], t["datatype"], [int(d) for d in t["shape"]]) for t in m["outputs"]] == [
        (t["name"], t["datatype"], t["shape"]) for t in http["outputs"]]


def test_infer_gives_the_predict_trajectories(server) -> None:
    base, target = server
    want = httpx.post(base + "/predict", json={"scenes": [{"agents": AGENTS}]},
                      timeout=30).json()["scenes"][0]["agents"]
    pos, valid = tensors(AGENTS)
    c = tg.InferenceServerClient(target)
    res = c.infer("ssp-all", infer_inputs(pos, valid))
    got = res.as_numpy("positions")
    assert got.dtype == np.float32 and got.shape == (3, 12, 2)
    np.testing.assert_allclose(got, [a["positions"] for a in want], atol=1e-4 + 2e-6)
    np.testing.assert_array_equal(res.as_numpy("fallback"),
                                  [a["source"] == "fallback" for a in want])
    only = c.infer("ssp-all", infer_inputs(pos, valid),
                   outputs=[tg.InferRequestedOutput("confidence")])
    assert only.get_response().outputs[0].name == "confidence" and len(
        only.get_response().outputs) == 1
    np.testing.assert_allclose(only.as_numpy("confidence"), [a["confidence"] for a in want],
                               atol=1e-4 + 1e-6)


def test_error_codes_carry_the_http_messages(server) -> None:
    base, target = server
    c = tg.InferenceServerClient(target)
    full, _ = tensors(AGENTS[:2])  # every point observed: the same tensor as JSON data
    for model, pos, code in (("nope", full, "NOT_FOUND"),
                             ("ssp-all", full[:, :, :1].copy(), "INVALID_ARGUMENT")):
        with pytest.raises(InferenceServerException) as e:
            c.infer(model, infer_inputs(pos))
        assert e.value.status() == f"StatusCode.{code}"
        body = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": list(pos.shape),
                            "data": pos.ravel().tolist()}]}
        http = httpx.post(f"{base}/v2/models/{model}/infer", json=body, timeout=10)
        assert e.value.message() == http.json()["error"]
    with pytest.raises(InferenceServerException) as e:
        c.infer("ssp-all", infer_inputs(full), parameters={"scene_id": "mars"})
    assert e.value.status() == "StatusCode.INVALID_ARGUMENT" and "unknown scene" in str(e.value)
    with pytest.raises(InferenceServerException) as e:
        c.get_model_metadata("ssp-all", model_version="0.0.0")
    assert e.value.status() == "StatusCode.NOT_FOUND"
    with pytest.raises(InferenceServerException) as e:  # a Triton extension
        c.get_model_config("ssp-all")
    assert e.value.status() == "StatusCode.UNIMPLEMENTED"


def test_concurrent_calls_from_several_channels(server) -> None:
    _, target = server
    pos, valid = tensors(AGENTS)
    ref = tg.InferenceServerClient(target).infer("ssp-all", infer_inputs(pos, valid))
    want = ref.as_numpy("positions")

    def calls(_: int) -> list[np.ndarray]:
        c = tg.InferenceServerClient(target)  # its own channel
        return [c.infer("ssp-all", infer_inputs(pos, valid)).as_numpy("positions")
                for _ in range(5)]

    with ThreadPoolExecutor(4) as pool:
        for got in pool.map(calls, range(4)):
            for g in got:
                np.testing.assert_allclose(g, want, atol=1e-5)


def test_api_keys_and_rate_limits_as_metadata(model_store, tmp_path) -> None:
    (tmp_path / "keys").write_text(f"robots predict {key_digest(KEY)}\n"
                                   f"reader read {key_digest('k-read-2b')}\n")
    proc, _, target = start(model_store, tmp_path, SSP_API_KEYS_FILE=str(tmp_path / "keys"),
                            SSP_RATE_LIMIT="3")
    try:
        c = tg.InferenceServerClient(target)
        pos, _ = tensors(AGENTS)
        assert c.is_server_live()  # open, as /v2/health
        for headers, code in (({}, "UNAUTHENTICATED"),
                              ({"authorization": "Bearer wrong"}, "UNAUTHENTICATED"),
                              ({"authorization": "Bearer k-read-2b"}, "PERMISSION_DENIED")):
            with pytest.raises(InferenceServerException) as e:
                c.infer("ssp-all", infer_inputs(pos), headers=headers)
            assert e.value.status() == f"StatusCode.{code}", headers
        ok = {"authorization": f"Bearer {KEY}"}
        time.sleep(1.1)
        got = [c.infer("ssp-all", infer_inputs(pos), headers=ok) for _ in range(3)]
        assert all(r.as_numpy("positions").shape == (3, 12, 2) for r in got)
        with pytest.raises(InferenceServerException) as e:
            c.infer("ssp-all", infer_inputs(pos), headers=ok)
        assert e.value.status() == "StatusCode.RESOURCE_EXHAUSTED"
        assert "rate limit of 'robots'" in e.value.message()
        assert KEY not in (tmp_path / "server.log").read_text()
    finally:
        stop_server(proc)


def _grpc_counts(mp_dir: Path) -> dict[int, float]:
    out = {}
    for f in mp_dir.glob("counter_*.db"):
        total = 0.0
        for key, value, _ts, _pos in MmapedDict.read_all_values_from_file(str(f)):
            _metric, name, labels, _help = json.loads(key)
            if name == "ssp_grpc_requests_total" and labels.get("method") == "ModelInfer":
                total += value
        out[int(f.stem.rsplit("_", 1)[1])] = total
    return out


def test_every_worker_serves_grpc(model_store, tmp_path) -> None:
    mp = tmp_path / "prom"
    proc, base, target = start(model_store, tmp_path, SSP_WORKERS="2",
                               PROMETHEUS_MULTIPROC_DIR=str(mp), SSP_TORCH_THREADS="1")
    try:
        pos, _ = tensors(AGENTS)
        for _ in range(40):  # a new channel (connection) each time
            ch = tg.InferenceServerClient(target)
            assert ch.infer("ssp-all", infer_inputs(pos)).as_numpy("positions").shape == (
                3, 12, 2)
            ch.close()
        time.sleep(0.5)
        counts = {p: n for p, n in _grpc_counts(mp).items() if n > 0}
        assert len(counts) == 2 and sum(counts.values()) == 40, counts
    finally:
        stop_server(proc)


def test_the_standard_health_check_answers_serving(server) -> None:
    """What a Kubernetes ``grpc`` probe calls: grpc.health.v1.Health/Check."""
    import grpc

    from app.grpc_front.health import SERVING, decode_service, encode_status

    with grpc.insecure_channel(server[1]) as ch:
        check = ch.unary_unary("/grpc.health.v1.Health/Check")
        assert check(b"", timeout=10) == encode_status(SERVING) == b"\x08\x01"
        named = b"\x0a" + bytes([30]) + b"inference.GRPCInferenceService"
        assert check(named, timeout=10) == b"\x08\x01"
        with pytest.raises(grpc.RpcError) as e:
            check(b"\x0a\x03foo", timeout=10)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
    assert decode_service(b"\x0a\x03foo") == "foo" and decode_service(b"") == ""
