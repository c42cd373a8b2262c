"""The HTTP side of :mod:`app.auth`: a dependency per scope, the agent rate limit, the audit log.

``Depends(require("predict"))`` on a route: 401 with ``WWW-Authenticate: Bearer`` for a missing
or unknown key, 403 for a key without the scope, 429 with ``Retry-After`` once the caller's
request bucket is empty (:func:`app.auth.admit`, the rule gRPC uses too); the caller's name is
then ``request.state.caller``. After a request is planned, :func:`charge_agents` takes its
agents from the caller's agent bucket (429 beyond). Every 401 / 403 and every admin call writes
one line to the ``app.audit`` log: the key's name (never the key), the route and the status.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import HTTPException, Request

from app.auth import ANONYMOUS, AuthError, admit, audit_log, presented_key, rate_limited


def audit(request: Request, name: str | None, status: int, what: str = "") -> None:
    """One audit line: key name (``-`` when none was recognised), method, route, status."""
    audit_log.info("key=%s %s %s status=%d%s", name or "-", request.method, request.url.path,
                   status, f" {what}" if what else "")


def _http(e: AuthError) -> HTTPException:
    headers = ({"WWW-Authenticate": "Bearer"} if e.status == 401 else
               {"Retry-After": str(e.retry_after_s)} if e.status == 429 else None)
    return HTTPException(e.status, e.message, headers=headers)


def require(scope: str) -> Callable[[Request], str]:
    """A dependency that admits callers whose key has ``scope`` (everyone without a key
    file) and takes one request from their bucket; returns the caller's name."""

    def check(request: Request) -> str:
        state = request.app.state
        key = presented_key(request.headers.get("authorization"),
                            request.headers.get("x-api-key"))
        try:
            name = admit(state.keys, state.limiter, key, scope,
                         f"{request.method} {request.url.path}")
        except AuthError as e:
            raise _http(e) from None
        request.state.caller = name
        return name

    check.__name__ = f"require_{scope}"
    return check


def charge_agents(request: Request, n: int) -> None:
    """Take ``n`` agents from the caller's agent bucket (429 with Retry-After when empty)."""
    state = request.app.state
    name = getattr(request.state, "caller", ANONYMOUS)
    wait = state.limiter.take_agents(name, n)
    if wait > 0:
        raise _http(rate_limited(name, "agents", wait, state.keys))
