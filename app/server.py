"""uvicorn's HTTP protocol with a request-header timeout, and the server options of the service.

uvicorn times out idle keep-alive connections only after a response: a connection that opens
and sends nothing, or part of a request's headers, is held for ever (one slow client per
connection can exhaust the server). :class:`HeaderTimeoutProtocol` closes a connection that has
not sent a complete request head within ``SSP_HEADER_TIMEOUT_S`` of opening, or of the end of
its previous response (answering 408 when part of a head had arrived). The body is then timed
by ``app.middleware.BodyLimitMiddleware`` (``SSP_BODY_TIMEOUT_S``), the response by
``SSP_REQUEST_TIMEOUT_S``.

``python -m app`` (and ``make serve``) run uvicorn with :func:`uvicorn_options`.
"""

from __future__ import annotations

import asyncio
from typing import Any

from app.settings import Settings, get_settings

try:  # uvicorn[standard] ships httptools; otherwise uvicorn's pure-Python h11 protocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as _Base
except ImportError:  # pragma: no cover
    from uvicorn.protocols.http.h11_impl import H11Protocol as _Base  # type: ignore[assignment]

_408 = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\n"
        b"connection: close\r\ncontent-length: %d\r\n\r\n%s")


class HeaderTimeoutProtocol(_Base):  # type: ignore[misc, valid-type]
    """uvicorn's HTTP protocol closing connections whose request head is late (see module)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.header_timeout_s = get_settings().header_timeout_s
        self._header_timer: asyncio.TimerHandle | None = None
        self._head_started = False

    def _waiting_for_head(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        self._head_started = False
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._on_header_timeout)

    def _on_header_timeout(self) -> None:
        self._header_timer = None
        if not self._waiting_for_head() or self.transport.is_closing():
            return  # a request is in progress: its body and response have their own limits
        if self._head_started:
            body = (b'{"detail": "request headers not received within %g s"}'
                    % self.header_timeout_s)
            self.transport.write(_408 % (len(body), body))
        self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        if data and self._waiting_for_head():
            self._head_started = True
        super().data_received(data)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        super().connection_lost(exc)


HTTP_PROTOCOL = f"{__name__}:HeaderTimeoutProtocol"


def uvicorn_options(s: Settings) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.run`` for the settings ``s``."""
    opts: dict[str, Any] = {"host": s.host, "port": s.port, "workers": s.workers,
                            "log_level": s.log_level.lower(), "http": HTTP_PROTOCOL,
                            "timeout_graceful_shutdown": s.shutdown_timeout_s,
                            "access_log": s.access_log}
    if s.tls_cert is not None:  # HTTPS: uvicorn's own TLS options
        opts.update(ssl_certfile=str(s.tls_cert), ssl_keyfile=str(s.tls_key))
    return opts
