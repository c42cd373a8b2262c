"""Issue 14's probes against a real ``python -m app`` process (uvicorn, loopback only):
incomplete requests time out, a client gone mid-body is counted as 499, and SIGTERM does not
wait longer than the graceful-shutdown timeout. Every server here stops itself (terminate,
then kill) and every socket has a timeout."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import orjson
import pytest
from app_testlib import REPO, agent, metric_value

TIMEOUT_S = 1  # the server's header and body timeouts in these tests


# ``python -m app`` (app.__main__.main: settings, server options, metrics directory) serving on
# a socket this test bound to port 0 and hands over: only the bind is replaced (uvicorn's fd),
# so no port is picked, released and bound again by the server (a race with other processes).
_LAUNCH = ("import sys, uvicorn, app.__main__ as launch; fd = int(sys.argv[1]); run = uvicorn.run; "
           "uvicorn.run = lambda target, **o: run(target, fd=fd, **{k: v for k, v in o.items() "
           "if k not in ('host', 'port')}); launch.main()")


def _start(model_store: Path, **env: str) -> tuple[subprocess.Popen, str, int]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    port = int(sock.getsockname()[1])
    full = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
            "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all", "SSP_LOG_LEVEL": "warning",
            "SSP_HOST": "127.0.0.1", "SSP_PORT": str(port), "SSP_WORKERS": "1", **env}
    full.pop("PROMETHEUS_MULTIPROC_DIR", None)
    proc = subprocess.Popen([sys.executable, "-c", _LAUNCH, str(sock.fileno())], cwd=REPO,
                            env=full, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            pass_fds=(sock.fileno(),))
    sock.close()  # the server holds its own copy
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    with httpx.Client(base_url=base, timeout=5) as http:
        while True:
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            try:
                if http.get("/readyz").status_code == 200:
                    return proc, base, port
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                _stop(proc)
                raise AssertionError("server not ready within 90 s")
            time.sleep(0.1)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def server(model_store: Path) -> Iterator[tuple[str, int]]:
    proc, base, port = _start(model_store, SSP_HEADER_TIMEOUT_S=str(TIMEOUT_S),
                              SSP_BODY_TIMEOUT_S=str(TIMEOUT_S))
    try:
        yield base, port
    finally:
        _stop(proc)


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.settimeout(10)
    return s


def _read_all(s: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (bounded by the timeout)."""
    out = b""
    while True:
        chunk = s.recv(65536)
        if not chunk:
            return out
        out += chunk


def _read_response(s: socket.socket) -> bytes:
    """One complete response (head and Content-Length body) of a keep-alive connection."""
    data = b""
    while b"\r\n\r\n" not in data:
        data += s.recv(65536)
    head, _, body = data.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length")))
    while len(body) < length:
        body += s.recv(65536)
    return head + b"\r\n\r\n" + body


def test_the_probes_answer_as_specified(server) -> None:
    base, _ = server
    strings = [{"id": str(i), "positions": [["1", "2"]]} for i in range(100_000)]
    cases = [
        ({"scenes": [{"agents": [{"id": "a", "positions": [[-1e5, 0], [1e5, 0]],
                                  "timestamps": [0, 2e-303]}]}]}, {}, 422),
        ({"scenes": [{"agents": [{"id": "a", "positions": [[-1e5, 0], [1e5, 0]]}]}]}, {}, 422),
        ({"scenes": [{"agents": strings}]}, {}, 422),
        ({"scenes": [{"agents": [{"id": "a", "positions": [[True, False]]}]}]}, {}, 422),
        ({"model": "", "scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}, {}, 422),
        ({"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}, {"content-type": "text/plain"},
         415),
        ({"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}, {"content-encoding": "gzip"}, 415),
        ({"scenes": [{"agents": [agent("a", (1.0, 1.0))]}]}, {}, 200),
    ]
    with httpx.Client(base_url=base, timeout=30) as http:
        for body, headers, status in cases:
            r = http.post("/predict", content=orjson.dumps(body),
                          headers={"content-type": "application/json", **headers})
            assert r.status_code == status, (status, r.text[:300])
            assert len(r.content) < 64 * 1024
        assert http.get("/v1/scenes/" + "x" * 60_000).status_code == 404


def test_healthz_answers_while_a_large_invalid_body_is_refused(server) -> None:
    """The issue's probe: 100k agents with string coordinates (4.4 MB) blocked /healthz for
    6.5 s and answered a 33.8 MB 422. The bound here is generous (a loaded CI machine)."""
    base, _ = server
    agents = [{"id": str(i), "positions": [["1", "2"]]} for i in range(100_000)]
    data = orjson.dumps({"scenes": [{"agents": agents}]})
    answers: list[httpx.Response] = []

    def big() -> None:
        with httpx.Client(base_url=base, timeout=60) as http:
            for _ in range(3):
                answers.append(http.post("/predict", content=data,
                                         headers={"content-type": "application/json"}))

    worst = 0.0
    t = threading.Thread(target=big)
    with httpx.Client(base_url=base, timeout=30) as http:
        t.start()
        while t.is_alive():
            t0 = time.monotonic()
            assert http.get("/healthz").status_code == 200
            worst = max(worst, time.monotonic() - t0)
        t.join()
    assert [r.status_code for r in answers] == [422] * 3
    assert all(len(r.content) < 2000 for r in answers)
    assert worst < 2.0, worst


def test_partial_headers_are_answered_408_and_closed(server) -> None:
    _, port = server
    with _connect(port) as s:
        t0 = time.monotonic()
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: appl")
        answer = _read_all(s)
        waited = time.monotonic() - t0
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"headers not received" in answer
    assert TIMEOUT_S * 0.8 <= waited < TIMEOUT_S + 5


def test_a_silent_connection_is_closed(server) -> None:
    _, port = server
    with _connect(port) as s:
        t0 = time.monotonic()
        assert _read_all(s) == b""
        assert time.monotonic() - t0 < TIMEOUT_S + 5


def test_a_keep_alive_connection_serves_requests_then_times_out_a_partial_head(server) -> None:
    _, port = server
    req = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    with _connect(port) as s:
        for _ in range(2):  # each response re-arms the header timer
            s.sendall(req)
            assert _read_response(s).startswith(b"HTTP/1.1 200")
        s.sendall(b"GET /healthz HTTP/1.1\r\n")
        assert _read_all(s).startswith(b"HTTP/1.1 408")


def test_a_partial_body_is_answered_408(server) -> None:
    _, port = server
    with _connect(port) as s:
        t0 = time.monotonic()
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1000\r\n\r\n{\"scenes\": [")
        answer = _read_all(s)
        waited = time.monotonic() - t0
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"request body not received within 1 s" in answer
    assert TIMEOUT_S * 0.8 <= waited < TIMEOUT_S + 5


def test_a_client_gone_mid_body_is_counted_as_499(server) -> None:
    base, port = server

    def closed() -> float:
        text = httpx.get(base + "/metrics", timeout=10).text
        return metric_value(text, "ssp_requests_total", endpoint="/predict", code="499")

    before = closed()
    with _connect(port) as s:
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1000\r\n\r\n{\"scenes\": [")
        time.sleep(0.2)
    for _ in range(100):
        if closed() == before + 1:
            break
        time.sleep(0.05)
    assert closed() == before + 1
    text = httpx.get(base + "/metrics", timeout=10).text
    assert metric_value(text, "ssp_requests_total", endpoint="/predict", code="500") == 0


def test_sigterm_waits_at_most_the_shutdown_timeout(model_store: Path) -> None:
    """A request still sending its body (body timeout 60 s) holds a plain uvicorn's exit for
    as long; SSP_SHUTDOWN_TIMEOUT_S=1 bounds it."""
    proc, _, port = _start(model_store, SSP_SHUTDOWN_TIMEOUT_S="1", SSP_BODY_TIMEOUT_S="60")
    try:
        with _connect(port) as s:
            s.sendall(b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 1000\r\n\r\n{")
            time.sleep(0.5)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
            waited = time.monotonic() - t0
        assert waited < 15, waited
        out = proc.stdout.read().decode() if proc.stdout else ""
        assert "timeout graceful shutdown exceeded" in out, out[-2000:]
    finally:
        _stop(proc)


def test_make_serve_and_python_m_app_use_the_server_options() -> None:
    from app.server import HTTP_PROTOCOL, uvicorn_options
    from app.settings import Settings

    opts = uvicorn_options(Settings(shutdown_timeout_s=7, port=9001))
    assert opts["http"] == HTTP_PROTOCOL and opts["timeout_graceful_shutdown"] == 7
    assert opts["port"] == 9001
    out = subprocess.run(["make", "--no-print-directory", "-n", "serve", "PORT=9001"], cwd=REPO,
                         capture_output=True,
                         text=True, timeout=30).stdout
    assert "python -m app" in out.splitlines()[-1] and "PORT=9001" in out.splitlines()[-1]
