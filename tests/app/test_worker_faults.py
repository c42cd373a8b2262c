"""Faults with two worker processes (``SSP_WORKERS=2``) under mixed traffic, at small scale.

* SIGKILL of one worker while six clients send mixed crowds: only the requests in flight on it
  fail, each ends within seconds (a killed process cannot answer; its clients see the
  connection reset, which a Service or ingress proxy turns into a 502/503), uvicorn starts a
  replacement, and every other request is answered 200 with every agent;
* SIGTERM with requests in flight: they are all answered, then the server exits 0.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
from app_testlib import agent, start_python_m_app, stop_server, wait_two_ready_workers

STORE = Path(__file__).resolve().parents[2] / "model_store"
CLIENTS = 6
CROWDS = (1, 2, 3, 5, 8, 13)
FAIL_WITHIN_S = 3.0


@dataclass
class Outcome:
    client: int
    t0: float
    t1: float
    status: int  # 0: the connection failed
    agents_ok: bool


def _body(rng: random.Random) -> dict:
    scenes = []
    for s in range(rng.randint(1, 2)):
        n = rng.choice(CROWDS)
        scenes.append({"agents": [agent(f"a{i}", (5.0 + 1.5 * i + 40 * s, 3.0 + 0.7 * i),
                                        n=rng.randint(1, 8)) for i in range(n)]})
    return {"model": rng.choice(["ssp-all", "slstm-all"]), "scenes": scenes}


def _client(base: str, c: int, stop: threading.Event, out: list[Outcome]) -> None:
    rng = random.Random(c)
    while not stop.is_set():
        body = _body(rng)
        t0 = time.monotonic()
        try:  # a new connection per request, so both workers get clients
            r = httpx.post(base + "/predict", json=body, headers={"Connection": "close"},
                           timeout=60)
            ok = r.status_code == 200 and [len(s["agents"]) for s in r.json()["scenes"]] == [
                len(s["agents"]) for s in body["scenes"]]
            out.append(Outcome(c, t0, time.monotonic(), r.status_code, ok))
        except httpx.TransportError:
            out.append(Outcome(c, t0, time.monotonic(), 0, False))


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "SSP_MODEL_STORE": str(STORE), "SSP_BACKGROUND_LOAD": "false",
            "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all,slstm-all",
            "SSP_WORKERS": "2", "PROMETHEUS_MULTIPROC_DIR": str(tmp_path / "prom"),
            "SSP_LOG_LEVEL": "warning", "SSP_TORCH_THREADS": "1", "SSP_ACCESS_LOG": "false"}


def test_a_killed_worker_fails_only_its_requests_in_flight_and_is_replaced(tmp_path) -> None:
    proc, port = start_python_m_app(_env(tmp_path), stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    mp_dir = tmp_path / "prom"
    outcomes: list[Outcome] = []
    stop = threading.Event()
    try:
        pids = wait_two_ready_workers(proc, base, mp_dir)
        threads = [threading.Thread(target=_client, args=(base, c, stop, outcomes))
                   for c in range(CLIENTS)]
        for t in threads:
            t.start()
        time.sleep(3.0)
        victim = min(pids)
        t_kill = time.monotonic()
        os.kill(victim, signal.SIGKILL)
        wait_two_ready_workers(proc, base, mp_dir, exclude=victim)
        t_replaced = time.monotonic()
        time.sleep(3.0)
        stop.set()
        for t in threads:
            t.join(90)
    finally:
        stop.set()
        stop_server(proc)
    failed = [o for o in outcomes if o.status != 200 or not o.agents_ok]
    # only requests in flight at the kill fail, at most one per client, none hangs
    assert all(o.t0 <= t_kill <= o.t1 for o in failed), failed
    assert len({o.client for o in failed}) == len(failed) <= CLIENTS
    assert all(o.t1 - t_kill <= FAIL_WITHIN_S for o in failed), failed
    assert all(o.status in (0, 503) for o in failed), failed
    before = [o for o in outcomes if o.t1 < t_kill]
    after = [o for o in outcomes if o.t0 > t_replaced]
    assert len(before) >= CLIENTS and len(after) >= CLIENTS, (len(before), len(after))
    assert all(o.status == 200 and o.agents_ok for o in before + after)
    assert proc.returncode == 0


def test_sigterm_answers_the_requests_in_flight_then_exits_0(tmp_path) -> None:
    proc, port = start_python_m_app(_env(tmp_path), stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_two_ready_workers(proc, base, tmp_path / "prom")
        body = {"scenes": [{"agents": [agent(f"a{i}", (5.0 + 60 * s + i, 3.0 + i))
                                       for i in range(5)]} for s in range(24)]}

        def post(_: int) -> httpx.Response:
            return httpx.post(base + "/predict", json=body, headers={"Connection": "close"},
                              timeout=60)

        with ThreadPoolExecutor(4) as pool:
            futs = [pool.submit(post, k) for k in range(4)]
            time.sleep(0.3)  # the four are in flight (24 windows each)
            assert not any(f.done() for f in futs)
            proc.send_signal(signal.SIGTERM)
            answers = [f.result(timeout=90) for f in futs]
        assert [r.status_code for r in answers] == [200] * 4
        assert all(len(r.json()["scenes"]) == 24 for r in answers)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            stop_server(proc)
    assert proc.returncode == 0, proc.stdout.read().decode()[-2000:] if proc.stdout else ""
