"""A real uvicorn process (two workers, multiprocess metrics) answering a real ETH/UCY window."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from app_testlib import REPO, metric_value

from ssp.data.ethucy import data_dir, load_recording

FRAME_S = 0.04  # ETH/UCY frame numbers step by 10 per 0.4 s


def eth_window(min_agents: int = 5) -> dict:
    """The first 8 consecutive listed frames of biwi_eth whose last frame has ``min_agents``
    agents; each agent sends the frames it appears in, with timestamps."""
    rec = load_recording(data_dir() / "trajectories" / "biwi_eth.txt")
    frames = np.unique(rec[:, 0])
    for i in range(len(frames) - 7):
        sel = frames[i:i + 8]
        last = rec[rec[:, 0] == sel[-1]]
        if len(last) < min_agents:
            continue
        agents = []
        for aid in last[:, 1]:
            rows = rec[(rec[:, 1] == aid) & np.isin(rec[:, 0], sel)]
            rows = rows[np.argsort(rows[:, 0])]
            agents.append({"id": f"{int(aid)}", "positions": rows[:, 2:4].tolist(),
                           "timestamps": (rows[:, 0] * FRAME_S).round(3).tolist()})
        return {"scenes": [{"agents": agents}]}
    raise AssertionError("no window found")


def _listening_socket() -> socket.socket:
    """A loopback socket bound to a port the OS picks (port 0), listening, inheritable: it is
    handed to uvicorn (``--fd``) as it is, so no other process can take the port between
    choosing it and serving on it."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(64)
    s.set_inheritable(True)
    return s


def test_uvicorn_answers_a_real_eth_window(model_store: Path, tmp_path: Path) -> None:
    sock = _listening_socket()
    port = int(sock.getsockname()[1])
    prom = tmp_path / "prom"
    prom.mkdir()
    env = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
           "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all",
           "PROMETHEUS_MULTIPROC_DIR": str(prom), "SSP_LOG_LEVEL": "warning"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--fd", str(sock.fileno()),
         "--workers", "2", "--log-level", "warning"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        pass_fds=(sock.fileno(),))
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=30) as http:
            for _ in range(600):
                try:
                    ready = http.get("/readyz")
                    if ready.status_code == 200:
                        break
                    assert ready.json()["status"] == "loading", ready.text
                except httpx.TransportError:
                    pass
                assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
                time.sleep(0.1)
            else:
                raise AssertionError("server not ready within 60 s")
            body = eth_window()
            sent = body["scenes"][0]["agents"]
            n_req = 4
            for _ in range(n_req):
                r = http.post("/predict", json=body)
                assert r.status_code == 200, r.text
                got = r.json()["scenes"][0]["agents"]
                assert [a["id"] for a in got] == [a["id"] for a in sent]
                for a, s in zip(got, sent, strict=True):
                    p = np.array(a["positions"])
                    assert p.shape == (12, 2) and np.isfinite(p).all()
                    assert np.linalg.norm(p[0] - s["positions"][-1]) < 2.0
            assert http.post("/predict", json={"scenes": []}).status_code == 422
            # Two workers, one exposition: the counts add up whichever worker answered.
            text = http.get("/metrics").text

            def value(name: str, **labels: str) -> float:
                return metric_value(text, name, **labels)

            band = "2-8" if len(sent) <= 8 else "9-32"
            assert value("ssp_requests_total", endpoint="/predict", code="200") == n_req
            assert value("ssp_requests_total", endpoint="/predict", code="422") == 1
            assert value("ssp_request_duration_seconds_count", agents=band) == n_req
            answered = (value("ssp_predictions_total", source="model")
                        + value("ssp_predictions_total", source="fallback"))
            assert answered == n_req * len(sent)
    finally:
        sock.close()  # the server holds its own copy
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
