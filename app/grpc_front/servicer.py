"""``inference.GRPCInferenceService``: ServerLive, ServerReady, ModelReady, ServerMetadata,
ModelMetadata, ModelInfer over the app's registry, scene store, keys and limiter.

Errors are gRPC status codes with the HTTP routes' messages: 400 INVALID_ARGUMENT, 401
UNAUTHENTICATED, 403 PERMISSION_DENIED, 404 NOT_FOUND, 429 RESOURCE_EXHAUSTED, 503 UNAVAILABLE,
504 DEADLINE_EXCEEDED, anything else INTERNAL. API keys arrive as the metadata
``authorization: Bearer <key>`` (or ``x-api-key``); the scopes are those of ``/v2``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import grpc
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc as pb_grpc

from app import metrics, oip_tracks, tracing
from app.auth import AuthError, admit, presented_key, rate_limited
from app.batching import QueueFull
from app.errors import service_error
from app.grpc_front.codec import decode_request, encode_response
from app.inference import EXTENSIONS, SERVER_NAME, infer_outputs, plan_infer, served_model
from app.serving import run_plan
from app.store import NotReady

log = logging.getLogger(__name__)
CODES = {400: grpc.StatusCode.INVALID_ARGUMENT, 401: grpc.StatusCode.UNAUTHENTICATED,
         403: grpc.StatusCode.PERMISSION_DENIED, 404: grpc.StatusCode.NOT_FOUND,
         413: grpc.StatusCode.RESOURCE_EXHAUSTED, 429: grpc.StatusCode.RESOURCE_EXHAUSTED,
         503: grpc.StatusCode.UNAVAILABLE, 504: grpc.StatusCode.DEADLINE_EXCEEDED}


class _Refused(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message


class InferenceServicer(pb_grpc.GRPCInferenceServiceServicer):
    """The six methods of the KServe v2 service over one app's state (``app.state``)."""

    def __init__(self, state: Any, version: str) -> None:
        self.state = state
        self.version = version

    # -- shared ------------------------------------------------------------------------------

    async def _fail(self, context: Any, method: str, exc: Exception) -> None:
        known = service_error(exc, self.state.registry, self.state.scenes)
        if isinstance(exc, _Refused):
            known = (exc.status, exc.message)
        if known is None:
            log.exception("unhandled error in gRPC %s", method)
            known = (500, "internal server error")
        status, message = known
        metrics.GRPC_REQUESTS.labels(method=method, code=str(status)).inc()
        await context.abort(CODES.get(status, grpc.StatusCode.INTERNAL), message)

    def _caller(self, context: Any, method: str, scope: str) -> str:
        md = {k.lower(): v for k, v in context.invocation_metadata() or ()}
        key = presented_key(md.get("authorization"), md.get("x-api-key"))
        try:
            return admit(self.state.keys, self.state.limiter, key, scope, f"grpc {method}")
        except AuthError as e:
            raise _Refused(e.status, e.message) from None

    def _model(self, name: str, version: str) -> Any:
        return served_model(self.state.registry, name, version or None)

    # -- methods -----------------------------------------------------------------------------

    async def ServerLive(self, request: Any, context: Any) -> Any:  # noqa: N802
        return pb.ServerLiveResponse(live=True)

    async def ServerReady(self, request: Any, context: Any) -> Any:  # noqa: N802
        return pb.ServerReadyResponse(ready=bool(self.state.registry.ready))

    async def ModelReady(self, request: Any, context: Any) -> Any:  # noqa: N802
        try:
            self._caller(context, "ModelReady", "read")
            self._model(request.name, request.version)
        except NotReady:  # known, still loading: not ready (not an error)
            return pb.ModelReadyResponse(ready=False)
        except Exception as e:
            await self._fail(context, "ModelReady", e)
        return pb.ModelReadyResponse(ready=True)

    async def ServerMetadata(self, request: Any, context: Any) -> Any:  # noqa: N802
        try:
            self._caller(context, "ServerMetadata", "read")
        except _Refused as e:
            await self._fail(context, "ServerMetadata", e)
        return pb.ServerMetadataResponse(name=SERVER_NAME, version=self.version,
                                         extensions=EXTENSIONS)

    async def ModelMetadata(self, request: Any, context: Any) -> Any:  # noqa: N802
        try:
            self._caller(context, "ModelMetadata", "read")
            meta = oip_tracks.model_metadata(self._model(request.name, request.version))
        except Exception as e:
            await self._fail(context, "ModelMetadata", e)
        res = pb.ModelMetadataResponse(name=meta["name"], versions=meta["versions"],
                                       platform=meta["platform"])
        for kind in ("inputs", "outputs"):
            for t in meta[kind]:
                getattr(res, kind).add(name=t["name"], datatype=t["datatype"], shape=t["shape"])
        return res

    async def ModelInfer(self, request: Any, context: Any) -> Any:  # noqa: N802
        t0 = time.perf_counter()
        md = {k.lower(): v for k, v in context.invocation_metadata() or ()}
        rid = tracing.request_id(md.get(tracing.REQUEST_ID_HEADER))
        token = tracing.REQUEST_ID.set(rid)
        try:
            await context.send_initial_metadata(((tracing.REQUEST_ID_HEADER, rid),))
            with tracing.request_span(self.state.tracer, "gRPC ModelInfer", md) as span:
                return await self._infer(request, context, span, t0)
        finally:
            tracing.REQUEST_ID.reset(token)

    async def _infer(self, request: Any, context: Any, span: Any, t0: float) -> Any:
        try:
            name = self._caller(context, "ModelInfer", "predict")
            model = self._model(request.model_name, request.model_version)
            if model.batcher.full:
                raise QueueFull(f"model {model.name!r}: {model.batcher.queue_size} requests "
                                f"queued")
            st = self.state
            req = await asyncio.to_thread(decode_request, request)
            plan, timeout_s = await asyncio.to_thread(plan_infer, req, model, st.scenes,
                                                      st.settings)
            wait = st.limiter.take_agents(name, plan.agent_count)
            if wait > 0:
                e = rate_limited(name, "agents", wait, st.keys)
                raise _Refused(e.status, e.message)
            t_planned = time.perf_counter()
            result = await run_plan(model, plan, timeout_s)
            t_merge = time.perf_counter()
            outputs = await asyncio.to_thread(infer_outputs, req, plan, result, model)
            response = encode_response(model.name, model.predictor.version, req.id, outputs)
        except Exception as e:
            await self._fail(context, "ModelInfer", e)
        metrics.GRPC_REQUESTS.labels(method="ModelInfer", code="200").inc()
        tracing.stage_spans(self.state.tracer, span, t_arrival=t0, t_planned=t_planned,
                            t_submit=result.t_submit, timing_ms=result.timing_ms,
                            t_merge=t_merge, t_end=time.perf_counter(), model=model.name,
                            agents=plan.agent_count, batch_windows=result.batch_windows)
        return response
