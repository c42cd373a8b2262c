"""The HTTP side of :mod:`app.auth`: a dependency per scope, the agent rate limit, the audit log.

``Depends(require("predict"))`` on a route: 401 with ``WWW-Authenticate: Bearer`` for a missing
or unknown key, 403 for a key without the scope, 429 with ``Retry-After`` once the caller's
request bucket is empty; the caller's name is then ``request.state.caller``. After a request is
planned, :func:`charge_agents` takes its agents from the caller's agent bucket (429 beyond).
Every 401 / 403 and every admin call writes one line to the ``app.audit`` log: the key's name
(never the key), the route and the status.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from fastapi import HTTPException, Request

from app import metrics
from app.auth import ANONYMOUS, AuthError, KeyStore, RateLimiter, audit_log, metric_name
from app.auth import presented_key as _presented


def audit(request: Request, name: str | None, status: int, what: str = "") -> None:
    """One audit line: key name (``-`` when none was recognised), method, route, status."""
    audit_log.info("key=%s %s %s status=%d%s", name or "-", request.method, request.url.path,
                   status, f" {what}" if what else "")


def _limited(request: Request, name: str, limit: str, wait_s: float) -> HTTPException:
    keys: KeyStore = request.app.state.keys
    metrics.RATE_LIMITED.labels(key=metric_name(name, keys.names), limit=limit).inc()
    retry = max(1, math.ceil(wait_s))
    return HTTPException(429, f"rate limit of {name!r} reached ({limit} per second): retry in "
                              f"{retry} s", headers={"Retry-After": str(retry)})


def require(scope: str) -> Callable[[Request], str]:
    """A dependency that admits callers whose key has ``scope`` (everyone without a key
    file) and takes one request from their bucket; returns the caller's name."""

    def check(request: Request) -> str:
        keys: KeyStore = request.app.state.keys
        key = _presented(request.headers.get("authorization"), request.headers.get("x-api-key"))
        try:
            name = keys.authorize(key, scope)
        except AuthError as e:
            metrics.AUTH_REFUSED.labels(code=str(e.status)).inc()
            audit(request, e.name, e.status, f"scope={scope}")
            headers = {"WWW-Authenticate": "Bearer"} if e.status == 401 else None
            raise HTTPException(e.status, e.message, headers=headers) from None
        request.state.caller = name
        limiter: RateLimiter = request.app.state.limiter
        wait = limiter.take_request(name)
        if wait > 0:
            raise _limited(request, name, "requests", wait)
        return name

    check.__name__ = f"require_{scope}"
    return check


def charge_agents(request: Request, n: int) -> None:
    """Take ``n`` agents from the caller's agent bucket (429 with Retry-After when empty)."""
    limiter: RateLimiter = request.app.state.limiter
    name = getattr(request.state, "caller", ANONYMOUS)
    wait = limiter.take_agents(name, n)
    if wait > 0:
        raise _limited(request, name, "agents", wait)
