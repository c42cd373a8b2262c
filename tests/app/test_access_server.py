"""Who may call what, through a real ``python -m app``: every route for no key, a wrong key, a
key without the route's scope and a key with it; the probes open; 401 with WWW-Authenticate;
the error shapes; keys never logged; the audit log; the key file re-read on SIGHUP and on
reload; rate limits (429 + Retry-After, counted by key name); tritonclient's and ssp_client's
headers; HTTPS; CORS; reload off by default."""

from __future__ import annotations

import os
import signal
import ssl
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import trustme
from app_testlib import agent, metric_value, start_python_m_app, stop_server

from app.auth import key_digest

KEYS = {"robots": ("predict", "k-robots-7f3a"), "reader": ("read", "k-reader-91cc"),
        "ops": ("read,admin", "k-ops-22de")}
BODY = {"scenes": [{"agents": [agent("a", (5.0, 3.0)), agent("b", (7.0, 4.0))]}]}
INFER = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": [1, 2, 2],
                     "data": [4.5, 7.2, 4.9, 7.4]}]}
# (method, path, body, scope)
ROUTES = [("POST", "/predict", BODY, "predict"),
          ("POST", "/v2/models/ssp-all/infer", INFER, "predict"),
          ("GET", "/v1/models", None, "read"), ("GET", "/v1/models/ssp-all", None, "read"),
          ("GET", "/v1/scenes", None, "read"), ("GET", "/v1/scenes/plaza", None, "read"),
          ("GET", "/v2", None, "read"), ("GET", "/v2/models/ssp-all", None, "read"),
          ("GET", "/v2/models/ssp-all/ready", None, "read"), ("GET", "/metrics", None, "read"),
          ("POST", "/v1/models/reload", None, "admin")]
OPEN = ["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/demo"]


@dataclass
class Server:
    base: str
    proc: subprocess.Popen
    log: Path
    keys: Path


def write_keys(path: Path, keys: dict[str, tuple[str, str]]) -> None:
    path.write_text("# test keys\n" + "".join(f"{n} {s} {key_digest(k)}\n"
                                             for n, (s, k) in keys.items()))


def wait_ready(base: str, proc: subprocess.Popen, **kw: object) -> None:
    for _ in range(600):
        assert proc.poll() is None, "the service exited"
        try:
            if httpx.get(base + "/readyz", timeout=2, **kw).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError("not ready")


def start(model_store: Path, tmp: Path, scheme: str = "http", **env: str) -> Server:
    log = tmp / "server.log"
    full = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
            "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all", "SSP_LOG_LEVEL": "info",
            "SSP_WORKERS": "1", **env}
    full.pop("PROMETHEUS_MULTIPROC_DIR", None)
    with open(log, "w") as f:
        proc, port = start_python_m_app(full, stdout=f, stderr=subprocess.STDOUT)
    return Server(f"{scheme}://127.0.0.1:{port}", proc, log, tmp / "keys")


@pytest.fixture(scope="module")
def keyed(model_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("keyed")
    write_keys(tmp / "keys", KEYS)
    s = start(model_store, tmp, SSP_API_KEYS_FILE=str(tmp / "keys"), SSP_ALLOW_RELOAD="true",
              SSP_METRICS_AUTH="true")
    try:
        wait_ready(s.base, s.proc)
        yield s
    finally:
        stop_server(s.proc)


def call(s: Server, method: str, path: str, body: object, headers: dict[str, str]
         ) -> httpx.Response:
    return httpx.request(method, s.base + path, json=body, headers=headers, timeout=60)


def _without(scope: str) -> str:
    return next(n for n, (sc, _) in KEYS.items() if scope not in sc.split(","))


def _with(scope: str) -> str:
    return next(n for n, (sc, _) in KEYS.items() if scope in sc.split(","))


@pytest.mark.parametrize("method, path, body, scope", ROUTES, ids=[p for _, p, _, _ in ROUTES])
def test_every_route_for_no_wrong_unscoped_and_scoped_keys(keyed, method, path, body, scope):
    field = "error" if path.startswith("/v2") else "detail"
    r = call(keyed, method, path, body, {})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "API key is required" in r.json()[field]
    r = call(keyed, method, path, body, {"Authorization": "Bearer k-nobody"})
    assert r.status_code == 401 and r.json()[field] == "unknown API key"
    assert r.headers["www-authenticate"] == "Bearer"
    who = _without(scope)
    r = call(keyed, method, path, body, {"X-API-Key": KEYS[who][1]})
    assert r.status_code == 403 and f"lacks the '{scope}' scope" in r.json()[field]
    assert KEYS[who][1] not in r.text  # never echoed
    r = call(keyed, method, path, body, {"Authorization": f"Bearer {KEYS[_with(scope)][1]}"})
    assert r.status_code == 200, r.text[:300]


def test_the_probes_and_the_demo_page_stay_open(keyed) -> None:
    for path in OPEN:
        assert httpx.get(keyed.base + path, timeout=30).status_code == 200, path


def test_audit_lines_name_the_key_never_the_key_itself(keyed) -> None:
    call(keyed, "POST", "/v1/models/reload", None, {"X-API-Key": KEYS["reader"][1]})
    call(keyed, "POST", "/v1/models/reload", None, {"X-API-Key": KEYS["ops"][1]})
    call(keyed, "GET", "/v1/models", None, {"X-API-Key": "k-wrong"})
    time.sleep(0.3)
    text = keyed.log.read_text()
    assert "app.audit: key=reader POST /v1/models/reload status=403 scope=admin" in text
    assert "app.audit: key=ops POST /v1/models/reload status=200" in text
    assert "app.audit: key=- GET /v1/models status=401 scope=read" in text
    for _, k in KEYS.values():
        assert k not in text
    assert "k-wrong" not in text


def test_sighup_and_reload_read_the_key_file_again(keyed) -> None:
    ops = {"X-API-Key": KEYS["ops"][1]}
    write_keys(keyed.keys, {**KEYS, "late": ("read", "k-late-0a0a")})
    # SIGHUP's default action ends the process: still serving after it means the handler ran
    # (the file is also looked at again within 5 s of a change, so the new key alone cannot
    # tell the two apart)
    keyed.proc.send_signal(signal.SIGHUP)
    for _ in range(50):
        r = call(keyed, "GET", "/v1/models", None, {"X-API-Key": "k-late-0a0a"})
        if r.status_code == 200:
            break
        time.sleep(0.1)
    assert r.status_code == 200 and keyed.proc.poll() is None
    write_keys(keyed.keys, {k: v for k, v in KEYS.items() if k != "reader"})
    r = call(keyed, "POST", "/v1/models/reload", None, ops)
    assert r.status_code == 200 and r.json()["keys"] == ["robots", "ops"]
    assert call(keyed, "GET", "/v1/models", None,
                {"X-API-Key": KEYS["reader"][1]}).status_code == 401  # revoked
    keyed.keys.write_text("broken line\n")
    r = call(keyed, "POST", "/v1/models/reload", None, ops)
    assert r.status_code == 422 and "the old keys stay" in r.json()["detail"]
    assert call(keyed, "GET", "/v1/models", None, ops).status_code == 200
    write_keys(keyed.keys, KEYS)
    assert call(keyed, "POST", "/v1/models/reload", None, ops).status_code == 200


def test_tritonclient_and_ssp_client_send_their_keys(keyed) -> None:
    import tritonclient.http as th
    from tritonclient.utils import InferenceServerException

    from ssp_client import Agent, SSPClient, SSPError

    tc = th.InferenceServerClient(keyed.base.removeprefix("http://"), network_timeout=30)
    inp = th.InferInput("positions", [1, 2, 2], "FP32")
    inp.set_data_from_numpy(np.array([[[4.5, 7.2], [4.9, 7.4]]], np.float32))
    res = tc.infer("ssp-all", [inp], headers={"Authorization": f"Bearer {KEYS['robots'][1]}"})
    assert res.as_numpy("positions").shape == (1, 12, 2)
    with pytest.raises(InferenceServerException, match="API key is required"):
        tc.infer("ssp-all", [inp])
    client = SSPClient(keyed.base, api_key=KEYS["robots"][1])
    assert KEYS["robots"][1] not in repr(client)
    pred = client.predict([Agent("a", [(4.5, 7.2), (4.9, 7.4)])])
    assert len(pred.scenes[0].agents) == 1
    with pytest.raises(SSPError) as e:
        SSPClient(keyed.base).predict([Agent("a", [(4.5, 7.2), (4.9, 7.4)])])
    assert e.value.status == 401


def test_rate_limits_answer_429_and_are_counted_by_key(model_store, tmp_path) -> None:
    write_keys(tmp_path / "keys", KEYS)
    s = start(model_store, tmp_path, SSP_API_KEYS_FILE=str(tmp_path / "keys"),
              SSP_RATE_LIMIT="2,10", SSP_MAX_AGENTS_PER_REQUEST="10")
    robots = {"X-API-Key": KEYS["robots"][1]}
    big = {"scenes": [{"agents": [agent(f"a{i}", (5.0 + i, 3.0)) for i in range(10)]}]}
    try:
        wait_ready(s.base, s.proc)
        assert call(s, "POST", "/predict", big, robots).status_code == 200  # 10 agents: burst
        r = call(s, "POST", "/predict", big, robots)  # the agent bucket is empty
        assert r.status_code == 429 and "agents per second" in r.json()["detail"]
        assert int(r.headers["retry-after"]) >= 1
        time.sleep(1.1)  # both request tokens back
        codes = [call(s, "GET", "/v1/scenes", None,
                      {"X-API-Key": KEYS["reader"][1]}).status_code for _ in range(3)]
        assert codes == [200, 200, 429]
        other = call(s, "GET", "/v1/scenes", None, {"X-API-Key": KEYS["ops"][1]})
        assert other.status_code == 200  # a bucket per key
        text = httpx.get(s.base + "/metrics", timeout=30).text  # SSP_METRICS_AUTH off: open
        assert metric_value(text, "ssp_rate_limited_total", key="robots", limit="agents") == 1
        assert metric_value(text, "ssp_rate_limited_total", key="reader", limit="requests") == 1
        assert metric_value(text, "ssp_auth_refused_total", code="401") == 0
    finally:
        stop_server(s.proc)


def test_https_cors_csp_and_reload_off_without_a_key_file(model_store, tmp_path) -> None:
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    cert.private_key_and_cert_chain_pem.write_to_path(str(tmp_path / "server.pem"))
    ca.cert_pem.write_to_path(str(tmp_path / "ca.pem"))
    s = start(model_store, tmp_path, scheme="https", SSP_TLS_CERT=str(tmp_path / "server.pem"),
              SSP_TLS_KEY=str(tmp_path / "server.pem"), SSP_CORS_ORIGINS="https://ui.example")
    verify = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))
    try:
        wait_ready(s.base, s.proc, verify=verify)
        r = httpx.post(s.base + "/predict", json=BODY, verify=verify, timeout=60)
        assert r.status_code == 200 and len(r.json()["scenes"][0]["agents"]) == 2
        with pytest.raises(httpx.ConnectError):  # our CA only: the default store refuses it
            httpx.get(s.base + "/healthz", timeout=10)
        with pytest.raises(httpx.RemoteProtocolError):  # plain HTTP on the TLS port
            httpx.get(s.base.replace("https", "http") + "/healthz", timeout=10)
        pre = httpx.options(s.base + "/predict", verify=verify, timeout=10, headers={
            "Origin": "https://ui.example", "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization,content-type"})
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == "https://ui.example"
        r = httpx.get(s.base + "/v1/models", verify=verify, timeout=10,
                      headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers
        csp = httpx.get(s.base + "/demo", verify=verify, timeout=10).headers
        assert "script-src 'self'" in csp["content-security-policy"]
        r = httpx.post(s.base + "/v1/models/reload", verify=verify, timeout=10)
        assert r.status_code == 403 and "SSP_ALLOW_RELOAD" in r.json()["detail"]
    finally:
        stop_server(s.proc)
