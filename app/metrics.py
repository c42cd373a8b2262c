"""Prometheus metrics (prometheus-client, base units, bounded label sets).

With several worker processes set ``PROMETHEUS_MULTIPROC_DIR`` to an empty directory before the
processes start (``python -m app`` does: it empties the directory, or creates one, first): every
process then writes its samples there and ``GET /metrics`` on any worker aggregates all of them
(prometheus-client's multiprocess mode), so counts add up. The directory reaches this module as
``Settings.prometheus_multiproc_dir``; each scrape first drops the live gauges of worker processes
that are gone (killed workers never reach their own ``mark_process_dead``), while their counters
and histograms stay, so totals never go down.

Metrics:

* ``ssp_request_duration_seconds{agents}``: wall time of a successful ``POST /predict`` from the
  request's arrival to the response being sent.
* ``ssp_stage_duration_seconds{stage,agents}``: per request, ``stage`` is ``queue`` (waiting for
  the batch worker), ``rasterise``, ``forward``, ``decode`` (of the batch(es) it rode in).
* ``ssp_scene_agents``: agents per scene; ``ssp_batch_scenes``: scenes per forward batch;
  ``ssp_batch_windows``: raster windows per forward batch.
* ``ssp_predictions_total{source}``: agents answered by the ``model`` or a ``fallback``;
  ``ssp_fallbacks_total{reason}`` splits the fallbacks by reason kind.
* ``ssp_requests_total{endpoint,code}``: every HTTP request by route template and status.
* ``ssp_model_info{model,version,variant,default}`` (1 per loaded model),
  ``ssp_queue_depth{model}``, ``ssp_queue_capacity{model}`` (``SSP_QUEUE_SIZE``; with several
  workers both are summed over the live workers, so their ratio is the pod's queue fill),
  ``ssp_ready`` (1 once every model is loaded and warmed up).

``agents`` is a band of the request's total agent count: ``1``, ``2-8``, ``9-32``, ``33-128``,
``129-512``, ``513+``.
"""

from __future__ import annotations

import os
from pathlib import Path

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

disable_created_metrics()  # no *_created series: half the lines, nothing lost for dashboards

AGENT_BANDS: tuple[tuple[int, str], ...] = (
    (1, "1"), (8, "2-8"), (32, "9-32"), (128, "33-128"), (512, "129-512"))
TOP_BAND = "513+"
STAGES = ("queue", "rasterise", "forward", "decode")
FALLBACK_REASONS = ("single_point", "short_history", "chain_lost", "non_finite")

# 1 ms .. 60 s, denser where the service lives (tens to hundreds of ms); the top buckets cover
# requests up to the longest SSP_REQUEST_TIMEOUT_S in use (60 s), so slow ones are not only +Inf.
LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1,
                   0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0,
                   30.0, 45.0, 60.0)
AGENT_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128)


def agents_band(n: int) -> str:
    """Label value of the agent-count band of ``n`` agents."""
    for hi, name in AGENT_BANDS:
        if n <= hi:
            return name
    return TOP_BAND


REQUEST_DURATION = Histogram(
    "ssp_request_duration_seconds", "POST /predict wall time, arrival to response sent.",
    ["agents"], buckets=LATENCY_BUCKETS)
STAGE_DURATION = Histogram(
    "ssp_stage_duration_seconds", "Per-request time in each stage of the prediction.",
    ["stage", "agents"], buckets=LATENCY_BUCKETS)
SCENE_AGENTS = Histogram("ssp_scene_agents", "Agents per scene.", buckets=AGENT_BUCKETS)
BATCH_SCENES = Histogram("ssp_batch_scenes", "Scenes per forward batch.", buckets=BATCH_BUCKETS)
BATCH_WINDOWS = Histogram("ssp_batch_windows", "Raster windows per forward batch.",
                          buckets=BATCH_BUCKETS)
PREDICTIONS = Counter("ssp_predictions", "Agents answered, by source.", ["source"])
GRPC_REQUESTS = Counter("ssp_grpc_requests", "gRPC calls by method and the HTTP status of "
                        "their outcome (200, 400, 401, 403, 404, 429, 500, 503, 504).",
                        ["method", "code"])
AUTH_REFUSED = Counter("ssp_auth_refused", "Calls refused for their key: 401 (none or "
                       "unknown), 403 (scope missing).", ["code"])
RATE_LIMITED = Counter("ssp_rate_limited", "Calls answered 429, by key name (the names of the "
                       "key file, 'anonymous', 'other') and limit (requests, agents).",
                       ["key", "limit"])
FALLBACKS = Counter("ssp_fallbacks", "Fallback predictions, by reason kind.", ["reason"])
REQUESTS = Counter("ssp_requests", "HTTP requests by route template and status code.",
                   ["endpoint", "code"])
MODEL_INFO = Gauge("ssp_model_info", "Loaded models (value 1).",
                   ["model", "version", "variant", "default"], multiprocess_mode="livemax")
QUEUE_DEPTH = Gauge("ssp_queue_depth", "Requests waiting for the batch worker.", ["model"],
                    multiprocess_mode="livesum")
QUEUE_CAPACITY = Gauge("ssp_queue_capacity", "Requests that may wait before 503 (queue_size).",
                       ["model"], multiprocess_mode="livesum")
READY = Gauge("ssp_ready", "1 once the default model is loaded and warmed up.",
              multiprocess_mode="livemin")

# Every label set exists from the start (at 0), so that rates and increases over a range count
# the first requests of a band too (a series that appears with its first sample has no increase).
for _band in (*(name for _, name in AGENT_BANDS), TOP_BAND):
    REQUEST_DURATION.labels(agents=_band)
    for _stage in STAGES:
        STAGE_DURATION.labels(stage=_stage, agents=_band)
for _s in ("model", "fallback"):
    PREDICTIONS.labels(source=_s)
for _r in FALLBACK_REASONS:
    FALLBACKS.labels(reason=_r)


def _process_gone(pid: int) -> bool:
    """True when no process ``pid`` runs here (a zombie, killed but not yet reaped, is gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process: alive
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return False


def mark_dead_workers(multiproc_dir: Path | str) -> list[int]:
    """Mark every process that left live gauges in ``multiproc_dir`` but no longer runs as dead
    (its live gauges no longer count); returns those pids."""
    from prometheus_client import multiprocess

    pids = set()
    for f in Path(multiproc_dir).glob("gauge_live*_*.db"):
        tail = f.stem.rsplit("_", 1)[1]
        if tail.isdigit():
            pids.add(int(tail))
    dead = sorted(p for p in pids if p != os.getpid() and _process_gone(p))
    for pid in dead:
        multiprocess.mark_process_dead(pid, str(multiproc_dir))
    return dead


def exposition(multiproc_dir: Path | str | None = None) -> tuple[bytes, str]:
    """``(body, content type)`` of the Prometheus text exposition for this process or, with a
    multiprocess directory, for all worker processes together."""
    if multiproc_dir:
        from prometheus_client import multiprocess

        mark_dead_workers(multiproc_dir)
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=str(multiproc_dir))
        return generate_latest(registry), CONTENT_TYPE_LATEST
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST


def mark_process_dead(pid: int, multiproc_dir: Path | str | None = None) -> None:
    """Drop a finished worker's live gauges (multiprocess mode only)."""
    if multiproc_dir:
        from prometheus_client import multiprocess

        multiprocess.mark_process_dead(pid, str(multiproc_dir))
