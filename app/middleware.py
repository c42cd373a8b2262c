"""Pure ASGI middleware: concurrency limit (503), request body limit (413) and body-read
timeout (408), per-request metrics.

Pure ASGI (not ``BaseHTTPMiddleware``) so the request scope is shared with the route and no
extra task is spawned per request.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from typing import Any

from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import metrics, tracing
from app.errors import is_v2

T0_KEY = "ssp.t0"
AGENTS_KEY = "ssp.agents"
_BODY_METHODS = {"POST", "PUT", "PATCH"}
# Probes and scrapes are answered whatever the load (the concurrency limit does not count them).
UNLIMITED_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})
CLIENT_CLOSED = 499  # status counted for a request whose client left before any response


async def _send_json(send: Send, status: int, body: dict[str, Any],
                     headers: list[tuple[bytes, bytes]] | None = None) -> None:
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(data)).encode()),
                            (b"connection", b"close"), *(headers or [])]})
    await send({"type": "http.response.body", "body": data})


class ConcurrencyLimitMiddleware:
    """Answer 503 (with ``Retry-After``) when ``limit`` HTTP requests are already in progress,
    before anything of the request is read; :data:`UNLIMITED_PATHS` are not counted."""

    def __init__(self, app: ASGIApp, limit: int, retry_after_s: int) -> None:
        self.app = app
        self.limit = limit
        self.retry_after_s = retry_after_s
        self.in_flight = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in UNLIMITED_PATHS:
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.limit:
            await _send_json(send, 503, {"detail": f"overloaded, retry later: {self.limit} "
                                                   "requests in progress"},
                             [(b"retry-after", str(self.retry_after_s).encode())])
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1


class BodyLimitMiddleware:
    """Answer 413 when a request body exceeds ``max_bytes``, 408 when it has not arrived
    whole within ``timeout_s`` of the first read.

    The ``Content-Length`` header is checked first (no byte is read for an announced oversize
    body); bodies without it (chunked) are counted while they stream. The accepted body is then
    replayed to the application. A client that disconnects while sending gets no answer (the
    metrics count it as :data:`CLIENT_CLOSED`).
    """

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float = 30.0) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in _BODY_METHODS:
            await self.app(scope, receive, send)
            return
        key = "error" if is_v2(scope.get("path", "")) else "detail"  # the OIP's error bodies
        too_large = {key: f"request body exceeds the limit of {self.max_bytes} bytes"}
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    announced = int(v)
                except ValueError:
                    await _send_json(send, 400, {key: "invalid Content-Length header"})
                    return
                if announced > self.max_bytes:
                    await _send_json(send, 413, too_large)
                    return
        chunks: list[bytes] = []
        size = 0
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                await _send_json(send, 408, {"detail": f"request body not received within "
                                                       f"{self.timeout_s:g} s"})
                return
            if msg["type"] == "http.disconnect":
                return
            body = msg.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                await _send_json(send, 413, too_large)
                return
            chunks.append(body)
            if not msg.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class MetricsMiddleware:
    """Count every request (``ssp_requests_total{endpoint,code}``) and time /predict.

    ``endpoint`` is the route template (``/v1/models/{name}``, ``/docs``, ``/openapi.json``),
    or ``unmatched`` for paths of no route; ``code`` is the status sent, :data:`CLIENT_CLOSED`
    (499) when the client left before any response. The arrival time is put in the scope under
    ``ssp.t0`` for the route's own ``timing_ms.total``.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self._templates: list[tuple[re.Pattern[str], str]] | None = None

    def _endpoint(self, scope: Scope) -> str:
        path = getattr(scope.get("route"), "path", None)
        if path:
            return str(path)
        # Routes that do not put themselves in the scope (FastAPI's /docs, /openapi.json), and
        # requests answered before routing (413, 408, 503): match the path against every route.
        if self._templates is None:
            app = scope.get("app")
            try:
                paths = list(app.openapi()["paths"]) if app is not None else []
            except Exception:  # no OpenAPI schema: label by the plain routes only
                paths = []
            templates = [(compile_path(p)[0], p) for p in paths]
            for r in getattr(app, "routes", None) or []:  # plain routes: /docs, /openapi.json
                if hasattr(r, "path_regex") and isinstance(getattr(r, "path", None), str):
                    templates.append((r.path_regex, r.path))
            self._templates = templates
        for regex, template in self._templates:
            if regex.match(scope.get("path", "")):
                return template
        return "unmatched"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        scope[T0_KEY] = t0
        status: int | None = None
        failed = True

        async def send_wrapper(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = int(msg["status"])
            await send(msg)

        try:
            await self.app(scope, receive, send_wrapper)
            failed = False
        finally:
            if status is None:
                status = 500 if failed else CLIENT_CLOSED
            endpoint = self._endpoint(scope)
            metrics.REQUESTS.labels(endpoint=endpoint, code=str(status)).inc()
            n = scope.get(AGENTS_KEY)
            if endpoint == "/predict" and status == 200 and n:
                metrics.REQUEST_DURATION.labels(agents=metrics.agents_band(int(n))).observe(
                    time.perf_counter() - t0)


class RequestIdMiddleware:
    """An ``X-Request-ID`` for every request (the caller's, or a new one) in the response and
    in every log line while it runs (:data:`app.tracing.REQUEST_ID`); with a tracer
    (``app.state.tracer``), the request's server span, continuing the caller's
    ``traceparent``, named after the route template once routed (``ssp.span`` in the scope)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        rid = tracing.request_id(headers.get(tracing.REQUEST_ID_HEADER))
        token = tracing.REQUEST_ID.set(rid)
        status = 0

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", []),
                                      (b"x-request-id", rid.encode())]
            await send(message)

        app_state = getattr(scope.get("app"), "state", None)
        tracer = getattr(app_state, "tracer", None)
        try:
            with tracing.request_span(tracer, f"{scope['method']} {scope['path']}",
                                      headers) as span:
                scope["ssp.span"] = span
                try:
                    await self.app(scope, receive, send_with_id)
                finally:
                    if span is not None:
                        route = getattr(scope.get("route"), "path", None)
                        if route:
                            span.update_name(f"{scope['method']} {route}")
                        span.set_attribute("http.response.status_code", status)
        finally:
            tracing.REQUEST_ID.reset(token)
