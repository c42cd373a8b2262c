"""Several worker processes: ``python -m app`` (what ``SSP_WORKERS=N make serve`` and the Docker
image run) with prometheus-client's multiprocess mode.

The real two-worker test: stale files of an earlier run are removed at start, 40 requests spread
over both workers show as 40 in one scrape (counters and histograms add up), and a killed
worker's live gauges stop counting while its counts stay. The helpers are also tested alone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from app_testlib import (
    agent,
    metric_value,
    scrape,
    start_python_m_app,
    stop_server,
    wait_two_ready_workers,
)
from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.mmap_dict import MmapedDict, mmap_key

from app import metrics
from app.__main__ import prepare_multiprocess_dir
from app.settings import Settings

N_REQUESTS = 40
N_AGENTS = 3
STALE_PID = 4_000_000  # above any pid_max: never a live process
BODY = {"scenes": [{"agents": [agent(f"a{i}", (5.0 + i, 3.0)) for i in range(N_AGENTS)]}]}


def _write_sample(path: Path, metric: str, name: str, labels: dict[str, str], help_text: str,
                  value: float) -> None:
    """One sample in a prometheus-client multiprocess file, as a worker would have left it."""
    d = MmapedDict(str(path))
    try:
        d.write_value(mmap_key(metric, name, list(labels), list(labels.values()), help_text),
                      value, 0.0)
    finally:
        d.close()


def _file_values(path: Path) -> dict[tuple[str, tuple], float]:
    out = {}
    for key, value, _ts, _pos in MmapedDict.read_all_values_from_file(str(path)):
        _metric, name, labels, _help = json.loads(key)
        out[(name, tuple(sorted(labels.items())))] = value
    return out


def _settled(read, want: float, timeout_s: float = 10.0) -> float:
    """``read()`` once it returns ``want``, or its last value after ``timeout_s``: a worker
    counts a request once the answer is sent (:class:`app.middleware.MetricsMiddleware`), so the
    client may see the answer a moment before the count."""
    t_end = time.monotonic() + timeout_s
    while (got := read()) != want and time.monotonic() < t_end:
        time.sleep(0.05)
    return got


def _post(base: str) -> int:
    r = httpx.post(base + "/predict", json=BODY, headers={"Connection": "close"}, timeout=30)
    return r.status_code


def test_two_workers_add_up_and_dead_workers_are_marked(model_store: Path,
                                                        tmp_path: Path) -> None:
    mp_dir = tmp_path / "prom"
    mp_dir.mkdir()
    # An earlier run's leftovers: 1000 answered requests and a stuck queue.
    _write_sample(mp_dir / f"counter_{STALE_PID}.db", "ssp_requests", "ssp_requests_total",
                  {"endpoint": "/predict", "code": "200"}, "", 1000)
    _write_sample(mp_dir / f"gauge_livesum_{STALE_PID}.db", "ssp_queue_depth",
                  "ssp_queue_depth", {"model": "ssp-all"}, "", 9)
    env = {**os.environ, "SSP_MODEL_STORE": str(model_store), "SSP_BACKGROUND_LOAD": "false",
           "SSP_WARMUP_PASSES": "1", "SSP_LOAD_MODELS": "ssp-all", "SSP_WORKERS": "2",
           "PROMETHEUS_MULTIPROC_DIR": str(mp_dir), "SSP_LOG_LEVEL": "warning",
           "SSP_TORCH_THREADS": "1"}
    proc, port = start_python_m_app(env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        pids = wait_two_ready_workers(proc, base, mp_dir)
        assert not list(mp_dir.glob(f"*_{STALE_PID}.db")), "stale files not removed at start"
        with ThreadPoolExecutor(8) as pool:
            codes = list(pool.map(lambda _: _post(base), range(N_REQUESTS)))
        assert codes == [200] * N_REQUESTS
        key = ("ssp_requests_total", (("code", "200"), ("endpoint", "/predict")))

        def counts() -> dict[int, float]:
            return {p: _file_values(mp_dir / f"counter_{p}.db").get(key, 0.0) for p in pids}

        _settled(lambda: sum(counts().values()), N_REQUESTS)
        per_worker = counts()
        assert sum(per_worker.values()) == N_REQUESTS, per_worker
        assert min(per_worker.values()) > 0, per_worker  # both workers answered some
        # Every scrape, whichever worker answers it, shows the sum over both workers.
        for _ in range(4):
            text = scrape(base)
            assert metric_value(text, "ssp_requests_total", endpoint="/predict",
                                code="200") == N_REQUESTS, per_worker
            assert metric_value(text, "ssp_request_duration_seconds_count",
                                agents="2-8") == N_REQUESTS
            assert metric_value(text, "ssp_request_duration_seconds_bucket", agents="2-8",
                                le="+Inf") == N_REQUESTS
            assert metric_value(text, "ssp_scene_agents_count") == N_REQUESTS
            answered = (metric_value(text, "ssp_predictions_total", source="model")
                        + metric_value(text, "ssp_predictions_total", source="fallback"))
            assert answered == N_REQUESTS * N_AGENTS
            assert metric_value(text, "ssp_queue_depth", model="ssp-all") == 0
            # the pod's queue: SSP_QUEUE_SIZE per worker, summed over the live workers
            assert metric_value(text, "ssp_queue_capacity", model="ssp-all") == 2 * 64
            assert metric_value(text, "ssp_ready") == 1

        # Kill one worker hard: it never reaches its own mark_process_dead. Pretend it died
        # with 5 requests queued; uvicorn starts a replacement.
        victim = min(pids)
        os.kill(victim, signal.SIGKILL)
        _write_sample(mp_dir / f"gauge_livesum_{victim}.db", "ssp_queue_depth",
                      "ssp_queue_depth", {"model": "ssp-all"}, "", 5)
        new = wait_two_ready_workers(proc, base, mp_dir, exclude=victim)
        assert victim not in new and len(new) == 2
        text = scrape(base)
        assert not list(mp_dir.glob(f"gauge_live*_{victim}.db"))
        assert metric_value(text, "ssp_queue_depth", model="ssp-all") == 0
        assert metric_value(text, "ssp_queue_capacity", model="ssp-all") == 2 * 64
        assert (mp_dir / f"counter_{victim}.db").is_file()  # its counts stay
        assert metric_value(text, "ssp_requests_total", endpoint="/predict",
                            code="200") == N_REQUESTS
        assert _post(base) == 200
        assert _settled(lambda: metric_value(scrape(base), "ssp_requests_total",
                                             endpoint="/predict", code="200"),
                        N_REQUESTS + 1) == N_REQUESTS + 1
    finally:
        stop_server(proc)
    assert proc.returncode == 0, proc.stdout.read().decode() if proc.stdout else ""


def test_prepare_multiprocess_dir_creates_and_empties(tmp_path: Path) -> None:
    d = tmp_path / "a" / "b"
    assert prepare_multiprocess_dir(d) == 0 and d.is_dir()
    (d / "counter_12.db").write_bytes(b"x")
    (d / "gauge_livesum_12.db").write_bytes(b"x")
    (d / "notes.txt").write_text("kept")
    assert prepare_multiprocess_dir(d) == 2
    assert [p.name for p in d.iterdir()] == ["notes.txt"]


def test_mark_dead_workers_drops_only_gone_processes(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    gone = int(done.stdout)
    alive = os.getppid()  # the shell or runner that started pytest
    for pid in (gone, alive):
        _write_sample(tmp_path / f"gauge_livesum_{pid}.db", "ssp_queue_depth",
                      "ssp_queue_depth", {"model": "m"}, "", 3)
        _write_sample(tmp_path / f"counter_{pid}.db", "ssp_requests", "ssp_requests_total",
                      {"endpoint": "/x", "code": "200"}, "", 2)
    assert metrics.mark_dead_workers(tmp_path) == [gone]
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([f"counter_{gone}.db", f"counter_{alive}.db",
                            f"gauge_livesum_{alive}.db"])
    text, _ = metrics.exposition(tmp_path)
    assert metric_value(text.decode(), "ssp_queue_depth", model="m") == 3
    assert metric_value(text.decode(), "ssp_requests_total", endpoint="/x", code="200") == 4


def test_multiproc_dir_is_a_setting(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(tmp_path))
    assert Settings().prometheus_multiproc_dir == tmp_path
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", "")
    assert Settings().prometheus_multiproc_dir is None
    monkeypatch.delenv("PROMETHEUS_MULTIPROC_DIR")
    assert Settings().prometheus_multiproc_dir is None


def test_latency_buckets_reach_a_minute() -> None:
    """A 20 s request lands in a finite bucket (<= 30 s), not only in +Inf."""
    reg = CollectorRegistry()
    h = Histogram("t_seconds", "t", buckets=metrics.LATENCY_BUCKETS, registry=reg)
    h.observe(20.0)
    h.observe(50.0)
    text = generate_latest(reg).decode()
    assert metric_value(text, "t_seconds_bucket", le="10.0") == 0
    assert metric_value(text, "t_seconds_bucket", le="30.0") == 1
    assert metric_value(text, "t_seconds_bucket", le="60.0") == 2
    assert metrics.LATENCY_BUCKETS[-1] >= 60.0
    assert list(metrics.LATENCY_BUCKETS) == sorted(set(metrics.LATENCY_BUCKETS))


@pytest.mark.parametrize("n, want", [(2, "True 2"), (0, "False unset")])
def test_the_launcher_caps_malloc_arenas_for_itself_and_its_workers(n: int, want: str) -> None:
    code = ("import os; from app.__main__ import limit_malloc_arenas; "
            f"ok = limit_malloc_arenas({n}); "
            "print(ok, os.environ.get('MALLOC_ARENA_MAX', 'unset'))")
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.strip() == want
