"""ssp_client against a real HTTP server (uvicorn on a loopback port, in a thread), and
scripts/serve_bg.py (`make up` / `make down`) as a background process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import uvicorn
from app_testlib import CELL_M, DRIFT_CELLS, REPO, make_settings

from app.main import create_app
from ssp_client import Agent, Scene, SSPClient, SSPError


def _free_port() -> int:
    """A port that was free a moment ago, for scripts/serve_bg.py, which (as `make up`) takes a
    port number and binds it itself: another process could take it in between (the servers
    of the other tests here get a socket bound to port 0 instead)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(model_store: Path, **settings: object) -> Iterator[str]:
    """uvicorn in a thread, serving on a socket bound to port 0 here (no port picked, released
    and bound again)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    app = create_app(make_settings(model_store, **settings))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}"
    SSPClient(url).wait_ready(30)
    yield url
    srv.should_exit = True
    t.join(10)
    sock.close()


@pytest.fixture(scope="module")
def server(model_store: Path) -> Iterator[str]:
    yield from _serve(model_store, load_models="*")


SMALL_BODY_BYTES = 64 * 1024


@pytest.fixture(scope="module")
def small_server(model_store: Path) -> Iterator[str]:
    """A service whose body limit is 64 kB."""
    yield from _serve(model_store, load_models="ssp-all", max_body_bytes=SMALL_BODY_BYTES)


def test_predict_typed(server: str) -> None:
    c = SSPClient(server)
    assert c.health()
    walk = [(1.0 + 0.3 * k, 2.0) for k in range(8)]
    pred = c.predict([Agent("a", walk), Agent("b", [(8.0, 8.0)])])
    assert pred.model["name"] == "ssp-all" and pred.model["pred_steps"] == 12
    a, b = pred.scenes[0].agents
    assert (a.id, a.source, b.source) == ("a", "model", "fallback")
    # the synthetic model drifts DRIFT_CELLS cells per step along +x from the last position
    xs = np.array(a.positions)[:, 0]
    assert np.allclose(xs, walk[-1][0] + DRIFT_CELLS * CELL_M * np.arange(1, 13), atol=1e-3)
    assert b.positions == [(8.0, 8.0)] * 12 and "one observed" in b.reason
    assert pred.scenes[0].by_id()["a"] is a


def test_scene_id_timestamps_and_model_by_name(server: str) -> None:
    c = SSPClient(server)
    assert [s["scene_id"] for s in c.scenes()] == ["plaza"]
    assert c.scene_map_png("plaza")[:4] == b"\x89PNG"
    ts = [0.0, 0.2, 0.4, 0.6, 0.8]  # 5 Hz: resampled to 0.4 s
    agent = Agent("t", [(1.0 + 0.15 * i, 1.0) for i in range(5)], ts)
    pred = c.predict_scenes([Scene([agent], "plaza")], model="ssp-lost")
    assert pred.model["name"] == "ssp-lost" and pred.scenes[0].scene_id == "plaza"
    assert pred.scenes[0].agents[0].source == "fallback"  # ssp-lost loses every chain
    assert "ssp-sem" in [m["name"] for m in c.models()["models"]]
    assert c.model("ssp-sem")["manifest"]["uses_semantics"] is True


def test_outputs_through_the_client(server: str) -> None:
    c = SSPClient(server)
    walk = [Agent("a", [(1.0 + 0.3 * k, 2.0) for k in range(8)])]
    full = c.predict(walk).scenes[0].agents[0]
    lean = c.predict(walk, outputs=["positions"]).scenes[0].agents[0]
    assert lean.positions == full.positions and lean.confidence is None and lean.extra == {}
    assert full.confidence is not None and "covariance" in full.extra
    with pytest.raises(SSPError) as e:
        c.predict(walk, outputs=["confidence"])
    assert e.value.status == 422 and "outputs" in str(e.value)
    with pytest.raises(SSPError) as e:  # the body carries modes: this model has none
        c.predict(walk, modes=2)
    assert e.value.status == 422 and "modes" in str(e.value)


def test_errors_raise_ssp_error(server: str) -> None:
    c = SSPClient(server)
    with pytest.raises(SSPError) as e:
        c.predict([Agent("a", [(1.0, 1.0)]), Agent("a", [(2.0, 2.0)])])
    assert e.value.status == 422 and isinstance(e.value.detail, list)
    assert "body.scenes.0.agents" in str(e.value)
    with pytest.raises(SSPError) as e:
        c.predict([Agent("a", [(1.0, 1.0)])], model="nope")
    assert e.value.status == 404 and "unknown model 'nope'" in str(e.value)
    with socket.socket() as closed, pytest.raises(SSPError) as e:
        closed.bind(("127.0.0.1", 0))  # bound, not listening: connections are refused
        SSPClient(f"http://127.0.0.1:{closed.getsockname()[1]}", timeout_s=2).models()
    assert e.value.status == 0 and "cannot reach" in str(e.value)


@pytest.mark.parametrize("agents", [500, 40_000], ids=["100 kB", "8 MB"])
def test_an_oversized_body_raises_the_services_413(small_server: str, agents: int) -> None:
    """The service answers 413 from Content-Length, before the body, and closes: the client
    reads that answer (it sends the body only after 100 Continue) instead of reporting a reset
    connection."""
    walkers = [Agent(f"w{i}", [(1.0 + 0.3 * k, 2.0 + i * 1e-3) for k in range(8)])
               for i in range(agents)]
    c = SSPClient(small_server, retries=0)
    for _ in range(3):
        with pytest.raises(SSPError) as e:
            c.predict(walkers)
        assert e.value.status == 413, e.value
        assert e.value.detail == f"request body exceeds the limit of {SMALL_BODY_BYTES} bytes"
    small = c.predict(walkers[:3])  # under the limit: the body follows 100 Continue
    assert [a.id for a in small.scenes[0].agents] == ["w0", "w1", "w2"]


def test_integer_ids_and_warnings_through_the_client(server: str) -> None:
    c = SSPClient(server)
    fast = Agent(7, [(1.0 + 10.0 * k, 2.0) for k in range(8)])  # 25 m/s
    pred = c.predict([fast, Agent("b", [(1.0 + 0.3 * k, 5.0) for k in range(8)])])
    a, b = pred.scenes[0].agents
    assert (a.id, b.id) == (7, "b")
    assert [w["type"] for w in a.warnings] == ["fast_agent"] and b.warnings == []
    assert "warnings" not in a.extra


def test_make_up_and_down(tmp_path: Path, model_store: Path) -> None:
    port = _free_port()
    env = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_LOAD_MODELS": "ssp-all",
           "SSP_WARMUP_PASSES": "1", "PYTHONPATH": str(REPO)}
    script = [sys.executable, str(REPO / "scripts" / "serve_bg.py")]
    up = subprocess.run([*script, "up", "--port", str(port), "--timeout-s", "60"], cwd=tmp_path,
                        env=env, capture_output=True, text=True, timeout=90)
    try:
        assert up.returncode == 0, up.stderr
        assert f"ready at http://127.0.0.1:{port}" in up.stdout
        assert SSPClient(f"http://127.0.0.1:{port}").ready()["models"] == ["ssp-all"]
        again = subprocess.run([*script, "up", "--port", str(port)], cwd=tmp_path, env=env,
                               capture_output=True, text=True, timeout=30)
        assert again.returncode == 1 and "already running" in again.stderr
    finally:
        down = subprocess.run([*script, "down"], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=30)
    assert down.returncode == 0 and "stopped" in down.stdout
    assert not (tmp_path / ".ssp-serve.pid").exists()
    time.sleep(0.2)
    assert not SSPClient(f"http://127.0.0.1:{port}", timeout_s=2).health()


def test_make_up_reports_a_failed_start(tmp_path: Path) -> None:
    env = {**os.environ, "SSP_MODEL_STORE": str(tmp_path / "empty"), "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "serve_bg.py"), "up", "--port",
                        str(_free_port()), "--timeout-s", "60"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=90)
    assert r.returncode == 1
    assert "failed to load its default model" in r.stderr and "ssp-all" in r.stderr
    assert not (tmp_path / ".ssp-serve.pid").exists()
