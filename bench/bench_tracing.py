"""What request ids and (absent) tracing cost per request: ``RequestIdMiddleware`` around a
trivial ASGI app against the bare app, with no tracer (no ``SSP_OTLP_ENDPOINT``) and with the
SDK's in-memory exporter, in one process, interleaved.

    python bench/bench_tracing.py            # 20000 calls per case, 5 rounds
    python bench/bench_tracing.py --calls 2000 --rounds 2

Prints the median over rounds of the mean microseconds per call of each case, and the added
cost of the middleware (target: below 200 us per request without an endpoint).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.middleware import RequestIdMiddleware  # noqa: E402
from app.tracing import make_tracer  # noqa: E402


async def _bare(scope, receive, send) -> None:
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"{}"})


async def _calls(app, n: int, tracer) -> float:
    state = SimpleNamespace(tracer=tracer)
    scope_base = {"type": "http", "method": "POST", "path": "/predict",
                  "headers": [(b"content-type", b"application/json"),
                              (b"traceparent",
                               b"00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01")],
                  "app": SimpleNamespace(state=state)}

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        return None

    t0 = time.perf_counter()
    for _ in range(n):
        await app(dict(scope_base), receive, send)
    return (time.perf_counter() - t0) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=20000)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

    traced = make_tracer(None, InMemorySpanExporter())
    cases = {"bare app": (_bare, None), "request id, no tracer": (RequestIdMiddleware(_bare),
                                                                  None),
             "request id + span (in-memory exporter)": (RequestIdMiddleware(_bare), traced)}
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(args.rounds):
        for name, (app, tracer) in cases.items():
            times[name].append(asyncio.run(_calls(app, args.calls, tracer)))
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k:40s} {v:8.2f} us per call")
    added = med["request id, no tracer"] - med["bare app"]
    print(f"added without an endpoint: {added:.2f} us per request (target < 200 us): "
          f"{'met' if added < 200 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
