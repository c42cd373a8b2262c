"""Request ids and traces: an ``X-Request-ID`` for every request (taken or made) in the answer and
in every log line of that request, and, with OpenTelemetry installed and ``SSP_OTLP_ENDPOINT``
set (the ``tracing`` extra), a span per request with child spans for the stages.

A request's span (``POST /predict``, ``POST /v2/models/{name}/infer``, gRPC ``ModelInfer``)
continues the caller's W3C ``traceparent`` and has the children ``parse`` (body read, checked
and planned), ``queue``, ``rasterise``, ``forward``, ``decode`` (the batch(es) the request rode
in, their times as the batcher measured them) and ``serialise``, with the model, the agent
count and the batch sizes (windows) as attributes. Without an endpoint no tracer exists and the
per-request cost is the request id alone (``bench/bench_tracing.py``).
"""

from __future__ import annotations

import contextvars
import logging
import re
import time
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

log = logging.getLogger(__name__)

REQUEST_ID = contextvars.ContextVar("ssp_request_id", default="-")
REQUEST_ID_HEADER = "x-request-id"
_ID_OK = re.compile(r"[A-Za-z0-9._:-]{1,128}")
# perf_counter (what the service times with) -> epoch nanoseconds (what spans carry)
_EPOCH_OFFSET_NS = time.time_ns() - time.perf_counter_ns()


def request_id(given: str | None) -> str:
    """The caller's request id when it is 1-128 safe characters, else a new one."""
    if given and _ID_OK.fullmatch(given):
        return given
    return uuid.uuid4().hex


def install_log_record_factory() -> None:
    """Every log record carries ``request_id`` (``-`` outside a request); idempotent."""
    old = logging.getLogRecordFactory()
    if getattr(old, "_ssp_request_id", False):
        return

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = old(*args, **kwargs)
        record.request_id = REQUEST_ID.get()
        return record

    factory._ssp_request_id = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(factory)


def epoch_ns(t_perf: float) -> int:
    return int(t_perf * 1e9) + _EPOCH_OFFSET_NS


def make_tracer(endpoint: str | None, exporter: Any = None) -> Any | None:
    """A tracer exporting to the OTLP/HTTP ``endpoint`` (or to ``exporter``, e.g. the SDK's
    in-memory one in tests); None when neither is given (tracing off).

    Raises:
        RuntimeError: an endpoint is set but OpenTelemetry is not installed.
    """
    if not endpoint and exporter is None:
        return None
    try:
        from opentelemetry.sdk.resources import Resource
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor, SimpleSpanProcessor
    except ImportError:
        raise RuntimeError("SSP_OTLP_ENDPOINT is set but OpenTelemetry is not installed: "
                           "pip install 'ssp-serve[tracing]'") from None
    provider = TracerProvider(resource=Resource.create({"service.name": "ssp-serve"}))
    if exporter is not None:
        provider.add_span_processor(SimpleSpanProcessor(exporter))
    else:
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

        provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter(endpoint=endpoint)))
    log.info("traces to %s", endpoint or type(exporter).__name__)
    return provider.get_tracer("ssp-serve")


@contextmanager
def request_span(tracer: Any | None, name: str, carrier: Mapping[str, str]) -> Iterator[Any]:
    """The request's server span, continuing the W3C ``traceparent`` of ``carrier`` (headers
    or gRPC metadata, lower-case keys); yields None when tracing is off."""
    if tracer is None:
        yield None
        return
    from opentelemetry.trace import SpanKind
    from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator

    ctx = TraceContextTextMapPropagator().extract(carrier=dict(carrier))
    with tracer.start_as_current_span(name, context=ctx, kind=SpanKind.SERVER) as span:
        span.set_attribute("ssp.request_id", REQUEST_ID.get())
        yield span


def stage_spans(tracer: Any | None, span: Any | None, *, t_arrival: float, t_planned: float,
                t_submit: float, timing_ms: Mapping[str, float], t_merge: float, t_end: float,
                model: str, agents: int, batch_windows: list[int]) -> None:
    """Child spans of ``span`` for the stages of one request, from the times the service
    measured (``perf_counter`` seconds; the batch stages from the batcher's milliseconds, laid
    end to end after the queue). Nothing when tracing is off."""
    if tracer is None or span is None:
        return
    from opentelemetry import trace

    span.set_attribute("ssp.model", model)
    span.set_attribute("ssp.agents", agents)
    span.set_attribute("ssp.batch_windows", batch_windows)
    ctx = trace.set_span_in_context(span)
    t = t_submit + timing_ms.get("queue", 0.0) / 1e3
    parts = [("parse", t_arrival, t_planned), ("queue", t_submit, t)]
    for stage in ("rasterise", "forward", "decode"):
        dt = timing_ms.get(stage, 0.0) / 1e3
        parts.append((stage, t, t + dt))
        t += dt
    parts.append(("serialise", t_merge, t_end))
    for name, a, b in parts:
        child = tracer.start_span(name, context=ctx, start_time=epoch_ns(a))
        if name in ("rasterise", "forward", "decode"):
            child.set_attribute("ssp.batch_windows", batch_windows)
        child.end(end_time=epoch_ns(max(a, b)))
