"""Locust load test of ``POST /predict`` with real ETH/UCY scenes, swept over agent counts.

    locust -f loadtest/locustfile.py --headless --host http://127.0.0.1:8000 \\
        --csv loadtest/results/manual/ssp --only-summary

(``loadtest/sweep.py`` runs it for every model and writes the tables; see loadtest/README.md.)

Each request carries one scene of N real agents (:mod:`payloads`: observed 8-step tracks from
the protocol windows of the ETH/UCY test files, several real windows combined with offsets for
the bigger counts, all inside a 19 m box so the service uses exactly one raster window). The
:class:`SweepShape` walks the agent counts: ``LOADTEST_USERS`` users for ``LOADTEST_POINT_S``
seconds per count. Requests are named ``/predict [agents=N]`` so locust's statistics split by
point; those sent in the first ``LOADTEST_WARMUP_S`` seconds of a point are named
``/predict [agents=N] warmup`` and left out of the sweep's tables. Users send back to back (no
wait time): with one user the latency has no queueing in it, with several it measures
throughput.

Environment variables (all optional):

* ``LOADTEST_MODEL``: model name sent in the body (default: the service's default model);
* ``LOADTEST_POINTS``: comma-separated agent counts (default ``1,4,21,64,256,1024``);
* ``LOADTEST_USERS`` (1), ``LOADTEST_POINT_S`` (20), ``LOADTEST_WARMUP_S`` (3);
* ``LOADTEST_SEED`` (0): which real windows are combined;
* ``LOADTEST_RAW_CSV``: write every request (``start_s,name,ms,ok,bytes``) to this file; the
  sweep's percentiles come from it (locust's own CSVs round response times).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

from locust import FastHttpUser, LoadTestShape, constant, events, task

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))

from payloads import encode, request_body  # noqa: E402

log = logging.getLogger("loadtest")

DEFAULT_POINTS = (1, 4, 21, 64, 256, 1024)
HEADERS = {"content-type": "application/json"}


def _env_float(name: str, default: float) -> float:
    v = os.environ.get(name, "").strip()
    return float(v) if v else default


def sweep_points() -> list[int]:
    """Agent counts of the sweep (``LOADTEST_POINTS``)."""
    v = os.environ.get("LOADTEST_POINTS", "").strip()
    if not v:
        return list(DEFAULT_POINTS)
    return [int(x) for x in v.split(",") if x.strip()]


def point_name(n: int, warmup: bool = False) -> str:
    """Request name of a sweep point (how locust and the sweep's tables split statistics)."""
    return f"/predict [agents={n}]" + (" warmup" if warmup else "")


MODEL = os.environ.get("LOADTEST_MODEL", "").strip() or None
POINTS = sweep_points()
USERS = int(_env_float("LOADTEST_USERS", 1))
POINT_S = _env_float("LOADTEST_POINT_S", 20.0)
WARMUP_S = _env_float("LOADTEST_WARMUP_S", 3.0)
SEED = int(_env_float("LOADTEST_SEED", 0))
BODIES: dict[int, bytes] = {}
_raw: dict[str, Any] = {"file": None}


@events.init.add_listener
def _on_init(environment: Any, **_: Any) -> None:
    """Build every body once, before the test (no JSON encoding while measuring)."""
    for n in POINTS:
        BODIES[n] = encode(request_body(n, model=MODEL, seed=SEED))
    log.info("bodies: %s", {n: len(b) for n, b in BODIES.items()})
    path = os.environ.get("LOADTEST_RAW_CSV", "").strip()
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "w", buffering=1)  # noqa: SIM115 - closed on quit
        f.write("start_s,name,ms,ok,bytes\n")
        _raw["file"] = f


@events.request.add_listener
def _on_request(name: str, response_time: float, response_length: int,
                exception: BaseException | None = None, start_time: float = 0.0,
                **_: Any) -> None:
    f = _raw["file"]
    if f is not None:
        f.write(f"{start_time:.6f},{name},{response_time:.3f},{int(exception is None)},"
                f"{response_length}\n")


@events.quitting.add_listener
def _on_quit(**_: Any) -> None:
    f = _raw["file"]
    if f is not None:
        f.close()
        _raw["file"] = None


class SweepShape(LoadTestShape):
    """``USERS`` users for ``POINT_S`` seconds per agent count, then stop (total bounded by
    ``len(POINTS) * POINT_S``)."""

    def __init__(self) -> None:
        super().__init__()
        self.index = 0

    @property
    def current(self) -> int:
        return POINTS[min(self.index, len(POINTS) - 1)]

    def in_warmup(self) -> bool:
        return self.get_run_time() - self.index * POINT_S < WARMUP_S

    def tick(self) -> tuple[int, float] | None:
        i = int(self.get_run_time() // POINT_S)
        if i >= len(POINTS):
            return None
        self.index = i
        return USERS, float(USERS)


class PredictUser(FastHttpUser):
    """Posts the current sweep point's scene back to back."""

    wait_time = constant(0)

    @task
    def predict(self) -> None:
        shape = self.environment.shape_class
        n = shape.current if shape is not None else POINTS[0]
        warm = shape.in_warmup() if shape is not None else False
        expect = f'"agent_count":{n},'.encode()
        with self.client.post("/predict", data=BODIES[n], headers=HEADERS,
                              name=point_name(n, warm), catch_response=True) as r:
            if r.status_code != 200:
                r.failure(f"HTTP {r.status_code}: {(r.text or '')[:200]}")
            elif expect not in (r.content or b""):
                r.failure(f"response without {expect.decode()}")
