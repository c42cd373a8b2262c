"""Exception handlers: every client mistake gets a 4xx JSON body, never a 500.

Bodies are ``{"detail": ...}`` (FastAPI's format) except under ``/v2``, where the Open Inference
Protocol's ``{"error": "..."}`` is used (tritonclient reads the message from there).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.batching import QueueFull
from app.limits import MAX_ECHO_CHARS, MAX_ERRORS
from app.oip import OIPError
from app.store import ModelNotFound, NotReady, SceneNotFound

log = logging.getLogger(__name__)

MAX_LOC_CHARS = 100  # longest field name a ``loc`` echoes back (an unknown key may be 1 MB)
MAX_MSG_CHARS = 500


def clip(s: str, n: int = MAX_ECHO_CHARS) -> str:
    """``s`` cut to ``n`` characters, saying how long it was."""
    return s if len(s) <= n else f"{s[:n]}...({len(s)} characters)"


def _json_safe(v: Any) -> Any:
    """Non-finite floats (which JSON cannot carry) as strings, recursively."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v


def _clip_ctx(v: Any) -> Any:
    if isinstance(v, str):
        return clip(v)
    if isinstance(v, dict):
        return {k: _clip_ctx(x) for k, x in list(v.items())[:MAX_ERRORS]}
    if isinstance(v, list | tuple):
        return [_clip_ctx(x) for x in v[:MAX_ERRORS]]
    return v


def capped(errors: Any, total: int | None = None) -> list[Any]:
    """The first :data:`MAX_ERRORS` of ``errors``, then one ``too_many_errors`` item with the
    number of the others (``total``: how many there are, when ``errors`` holds only some)."""
    total = len(errors) if total is None else total
    out = list(errors[:MAX_ERRORS])
    if total > MAX_ERRORS:
        out.append(too_many_errors(total, MAX_ERRORS))
    return out


def too_many_errors(total: int, listed: int) -> dict[str, Any]:
    """The item that stands for the ``total - listed`` problems a 422 does not list."""
    more = total - listed
    msg = (f"{more} more problems not listed (the first {listed} are)" if listed else
           f"{total} problems, too many to list (each unknown field is one)")
    return {"type": "too_many_errors", "loc": ("body",), "input": None, "msg": msg,
            "ctx": {"not_listed": more}}


def _is_capped(errors: list[Any]) -> bool:
    n = len(errors)
    return n <= MAX_ERRORS or (n <= MAX_ERRORS + 1 and hasattr(errors[-1], "get")
                               and errors[-1].get("type") == "too_many_errors")


def validation_detail(errors: Any) -> list[dict[str, Any]]:
    """FastAPI's 422 ``detail`` list, JSON-safe and bounded in size: at most
    :data:`MAX_ERRORS` problems (:func:`capped`); the offending ``input`` kept only when it is
    a scalar, and a string only up to :data:`MAX_ECHO_CHARS` (a NaN coordinate would otherwise
    make the error itself unserialisable, and echoing whole agent lists, or the whole body of a
    ``json_invalid``, back bloats the answer); field names in ``loc`` and strings in ``msg``
    and ``ctx`` cut."""
    errors = list(errors)
    if not _is_capped(errors):
        errors = capped(errors)
    out = []
    for e in errors:
        d = {k: v for k, v in dict(e).items() if k not in ("input", "url")}
        d["loc"] = [clip(x, MAX_LOC_CHARS) if isinstance(x, str) else x
                    for x in d.get("loc", ())][:16]
        d["msg"] = clip(str(d.get("msg", "")), MAX_MSG_CHARS)
        if "ctx" in d:
            d["ctx"] = _clip_ctx(d["ctx"])
        inp = e.get("input") if hasattr(e, "get") else None
        if isinstance(inp, str) and len(inp) > MAX_ECHO_CHARS:
            inp = None
        if inp is None or isinstance(inp, str | int | float | bool):
            d["input"] = inp
        out.append(_json_safe(jsonable_encoder(d)))
    return out


V2_PREFIX = "/v2"


def is_v2(path: str) -> bool:
    """Whether ``path`` belongs to the Open Inference Protocol routes."""
    return path == V2_PREFIX or path.startswith(V2_PREFIX + "/")


def _error(request: Request, status: int, message: str,
           headers: dict[str, str] | None = None) -> JSONResponse:
    key = "error" if is_v2(request.url.path) else "detail"
    return JSONResponse(status_code=status, content={key: message}, headers=headers)


def service_error(exc: Exception, registry: Any, scenes: Any) -> tuple[int, str] | None:
    """``(HTTP status, message)`` of the service's own exceptions, the same for every front
    end (HTTP here, gRPC in :mod:`app.grpc_front`); None for any other exception."""
    if isinstance(exc, OIPError):
        return exc.status, exc.message
    if isinstance(exc, ModelNotFound):
        return 404, (f"unknown model {clip(str(exc.args[0]))!r}; "
                     f"served: {sorted(registry.models)}")
    if isinstance(exc, SceneNotFound):
        return 404, f"unknown scene {clip(str(exc.args[0]))!r}; known: {sorted(scenes.scenes)}"
    if isinstance(exc, NotReady):
        return 503, f"not ready: {exc}"
    if isinstance(exc, QueueFull):
        return 503, f"overloaded, retry later: {exc}"
    if isinstance(exc, StarletteHTTPException):
        return exc.status_code, str(exc.detail)
    return None


def install(app: FastAPI, retry_after_s: int) -> None:
    """Register the handlers on ``app``."""
    retry = {"Retry-After": str(retry_after_s)}

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        if is_v2(request.url.path):
            msg = "; ".join(f"{'.'.join(map(str, e.get('loc', ())))}: {e.get('msg')}"
                            for e in exc.errors())
            return _error(request, 400, msg)
        return JSONResponse(status_code=422, content={"detail": validation_detail(exc.errors())})

    @app.exception_handler(OIPError)
    async def _oip(request: Request, exc: OIPError) -> JSONResponse:
        return _error(request, exc.status, exc.message)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Any:
        if is_v2(request.url.path):
            return _error(request, exc.status_code, str(exc.detail), exc.headers)
        return await http_exception_handler(request, exc)

    async def _service(request: Request, exc: Exception) -> JSONResponse:
        status, message = service_error(exc, request.app.state.registry,  # type: ignore[misc]
                                        request.app.state.scenes)
        return _error(request, status, message, retry if status == 503 else None)

    for kind in (ModelNotFound, SceneNotFound, NotReady, QueueFull):
        app.add_exception_handler(kind, _service)  # type: ignore[arg-type]

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(request, 500, "internal server error")
