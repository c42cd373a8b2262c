"""A real Prometheus (the OS package, as ``make monitor`` runs it) scraping a briefly-running
service: every query of the Grafana dashboard, its template variables, the recording and alert
rules and the prometheus-adapter rule behind the HPA run against it without error, and return
data. Bounded: the service and Prometheus run for about 20 s and are stopped in any case.

``prometheus`` missing fails these tests (``make test`` installs it).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "loadtest"))

import promstats  # noqa: E402
import sweep  # noqa: E402
from app_testlib import (  # noqa: E402
    DRIFT_CELLS,
    SyntheticSSP,
    agent,
    start_python_m_app,
    write_model,
)

from tools.prom_local import LocalPrometheus, quantiles_between, render_config  # noqa: E402

DASHBOARD = REPO / "deploy" / "grafana" / "ssp-serve.json"
ADAPTER = REPO / "deploy" / "k8s" / "prometheus-adapter-rules.yaml"
# What Grafana substitutes before it sends a query (the test's stand-ins).
GRAFANA_VARS = {"$__rate_interval": "30s", "$__interval": "5s", "$job": "ssp-serve",
                "$agents": ".+"}


def _http(method: str, url: str, body: dict | None = None) -> int:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def substitute(expr: str) -> str:
    for k in sorted(GRAFANA_VARS, key=len, reverse=True):
        expr = expr.replace(k, GRAFANA_VARS[k])
    assert "$" not in expr, f"unsubstituted Grafana variable in {expr!r}"
    return expr


def dashboard_queries(dash: dict) -> list[tuple[str, str]]:
    """``(panel title, expr)`` of every target of every panel (rows' panels included)."""
    out = []

    def walk(panels: list[dict]) -> None:
        for p in panels:
            for t in p.get("targets", []):
                out.append((p["title"], t["expr"]))
            walk(p.get("panels", []))

    walk(dash["panels"])
    return out


@pytest.fixture(scope="module")
def service_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``python -m app`` (one worker, multiprocess dir set) on synthetic models: ``ssp-all``
    and ``ssp-lost`` (every agent a fallback)."""
    store = tmp_path_factory.mktemp("store")
    write_model(store, "ssp-all", SyntheticSSP(DRIFT_CELLS))
    write_model(store, "ssp-lost", SyntheticSSP(DRIFT_CELLS, p_scale=0.0))
    env = {**os.environ, "SSP_MODEL_STORE": str(store), "SSP_BACKGROUND_LOAD": "false",
           "SSP_WARMUP_PASSES": "1", "PROMETHEUS_MULTIPROC_DIR": str(tmp_path_factory.mktemp("mp")),
           "SSP_LOG_LEVEL": "warning", "SSP_TORCH_THREADS": "1"}
    proc, port = start_python_m_app(env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        t_end = time.time() + 60
        while _ready(url) != 200:
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.time() < t_end, "service not ready in 60 s"
            time.sleep(0.2)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _ready(url: str) -> int:
    try:
        return _http("GET", url + "/readyz")
    except OSError:
        return 0


def _traffic(url: str, n: int) -> None:
    for i in range(n):
        body = {"scenes": [{"agents": [agent(f"a{k}", (5.0 + k, 3.0)) for k in range(1 + i % 3)]}]}
        if i % 4 == 3:
            body["model"] = "ssp-lost"
        assert _http("POST", url + "/predict", body) == 200
    assert _http("POST", url + "/predict", {"scenes": []}) == 422


@pytest.fixture(scope="module")
def prom(service_url: str) -> Iterator[LocalPrometheus]:
    target = service_url.removeprefix("http://")
    with LocalPrometheus([target], scrape_interval="1s") as p:
        # Requests spread over several scrapes, so rates and increases are non-zero.
        t_end = time.time() + 6
        while time.time() < t_end:
            _traffic(service_url, 8)
            time.sleep(0.3)
        time.sleep(2.5)  # the last requests scraped and the rules evaluated on them
        # the end of the traffic, for queries whose window must still hold it however long
        # the tests before them take (a 30 s rate is 0 once the traffic is 30 s old)
        p.traffic_end_s = time.time()  # type: ignore[attr-defined]
        yield p


def test_local_config_scrapes_the_service(prom: LocalPrometheus) -> None:
    up = prom.query('up{job="ssp-serve"}')
    assert [r["value"][1] for r in up] == ["1"]
    cfg = render_config(["127.0.0.1:9"], "2s")
    assert cfg["scrape_configs"][0]["static_configs"] == [{"targets": ["127.0.0.1:9"]}]
    assert all(Path(f).is_absolute() and Path(f).is_file() for f in cfg["rule_files"])


def test_every_rule_loads_and_evaluates(prom: LocalPrometheus) -> None:
    groups = prom.api("rules")["groups"]
    rules = [r for g in groups for r in g["rules"]]
    names = {r["name"] for r in rules}
    assert {"agents:ssp_request_duration_seconds:p95_5m", "SspLatencyObjectiveMissed",
            "SspQueueSaturated", "SspNotReady"} <= names
    bad = [(r["name"], r.get("lastError")) for r in rules if r["health"] != "ok"]
    assert not bad
    for r in rules:
        if r["type"] == "recording":
            assert prom.query(r["name"]), f"recording rule {r['name']} produced no series"
    firing = [a["labels"]["alertname"] for a in prom.api("alerts")["alerts"]]
    assert "SspNotReady" not in firing and "SspDown" not in firing


def test_every_dashboard_query_runs_and_returns_data(prom: LocalPrometheus) -> None:
    dash = json.loads(DASHBOARD.read_text())
    queries = dashboard_queries(dash)
    titles = {t for t, _ in queries}
    for want in ("Request latency heatmap: $agents agents", "Stage p50 per agent band (5m)",
                 "Queue depth per pod and model", "Throughput", "Fallbacks/s by reason",
                 "Scenes per forward batch"):
        assert want in titles
    empty = []
    for title, expr in queries:
        res = prom.query(substitute(expr))  # raises on any error
        if not res:
            empty.append((title, expr))
    assert not empty, empty
    fallbacks = prom.query(substitute(
        'sum by (reason) (rate(ssp_fallbacks_total{job="$job"}[$__rate_interval]))'),
        at=prom.traffic_end_s)  # type: ignore[attr-defined]
    assert any(float(r["value"][1]) > 0 for r in fallbacks), fallbacks  # ssp-lost answered


def test_dashboard_template_variables_resolve(prom: LocalPrometheus) -> None:
    dash = json.loads(DASHBOARD.read_text())
    for var in dash["templating"]["list"]:
        if var["type"] != "query":
            continue
        m = re.fullmatch(r"label_values\((.+), (\w+)\)", var["query"]["query"])
        assert m, var["query"]
        series, label = substitute(m.group(1)), m.group(2)
        values = prom.api(f"label/{label}/values", **{"match[]": series})
        assert values, (var["name"], series)
    bands = prom.api("label/agents/values",
                     **{"match[]": 'ssp_request_duration_seconds_count{job="ssp-serve"}'})
    assert {"1", "2-8"} <= set(bands)


def test_adapter_rule_query_gives_a_value_per_pod(prom: LocalPrometheus) -> None:
    cfg = yaml.safe_load(yaml.safe_load(ADAPTER.read_text())["data"]["config.yaml"])
    (rule,) = cfg["rules"]
    # prometheus-adapter's template, filled as it would be for one pod (locally: the
    # instance label stands in for pod).
    q = (rule["metricsQuery"].replace("<<.GroupBy>>", "instance")
         .replace("<<.Series>>", re.match(r"^(\w+)", rule["seriesQuery"]).group(1))
         .replace("<<.LabelMatchers>>", 'job="ssp-serve"'))
    res = prom.query(q)
    assert len(res) == 1 and float(res[0]["value"][1]) >= 0


def test_server_side_quantiles_between_two_times(prom: LocalPrometheus,
                                                 service_url: str) -> None:
    """What ``loadtest/sweep.py --prometheus`` reports: quantiles of one time range only."""
    time.sleep(1.5)
    t0 = time.time()
    for _ in range(10):
        body = {"scenes": [{"agents": [agent(f"a{k}", (5.0 + k, 3.0)) for k in range(40)]}]}
        assert _http("POST", service_url + "/predict", body) == 200
    t1 = time.time()
    time.sleep(2.5)
    q = quantiles_between(prom, t0, t1)
    assert set(q) == {"33-128"}, q  # the earlier 1-3 agent traffic is outside the range
    assert 0 < q["33-128"][0.5] <= q["33-128"][0.95] <= q["33-128"][0.99] < 10


def test_sweep_reads_prometheus_quantiles_per_point(prom: LocalPrometheus,
                                                   service_url: str) -> None:
    """``sweep.py --prometheus``'s path on rows as locust writes them (wall-clock starts): a
    point's quantiles come from its own span and band, warm-up rows left out."""
    rows = []
    for n, reps in ((200, 8), (1, 8)):
        for k in range(reps):
            body = {"scenes": [{"agents": [agent(f"a{i}", (5.0 + i % 15, 3.0 + i // 15))
                                           for i in range(n)]}]}
            t = time.time()
            assert _http("POST", service_url + "/predict", body) == 200
            name = f"/predict [agents={n}]" + (" warmup" if k == 0 else "")
            rows.append({"start_s": t, "name": name, "ms": 1e3 * (time.time() - t),
                         "ok": True, "bytes": 0})
        time.sleep(1.5)
    got = promstats.point_quantiles(prom, rows, sweep.NAME_RE, scrape_s=1.0)
    assert set(got) == {200, 1}
    assert got[200]["band"] == "129-512" and not got[200]["shared_band"]
    client = sweep.latency_table(rows)
    for n in (200, 1):
        assert 0 < got[n]["p50"] <= got[n]["p95"] <= got[n]["p99"] < 10_000
        # The server's time is part of the client's: its p50 cannot be far above it
        # (bucket interpolation can put it up to one bucket higher).
        assert got[n]["p50"] < 2.0 * client[n].p99 + 5.0, (got[n], client[n])
    md = promstats.markdown_prometheus({"m": client}, {"m": got})
    assert md.count("\n") == 3 and "| m | 200 |" in md
