"""The gRPC server of one worker: ``grpc.aio`` on ``SSP_HOST:SSP_GRPC_PORT`` in the worker's
own event loop (the one uvicorn runs), so ``ModelInfer`` awaits the same batcher futures as
the HTTP routes. With ``SSP_WORKERS`` > 1 every worker binds the port with ``SO_REUSEPORT``
(grpc's default on Linux) and the kernel spreads connections over them."""

from __future__ import annotations

import logging
from typing import Any

import grpc
from tritonclient.grpc import service_pb2_grpc as pb_grpc

from app.grpc_front.health import health_handler
from app.grpc_front.servicer import InferenceServicer

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES_SLACK = 1024 * 1024  # protobuf framing beyond the body limit


async def start_grpc(state: Any, version: str) -> Any | None:
    """Start serving (None when ``SSP_GRPC_PORT`` is 0). Messages are limited to the HTTP body
    limit (``SSP_MAX_BODY_BYTES``) plus framing: a larger one is RESOURCE_EXHAUSTED.

    Raises:
        RuntimeError: the port cannot be bound.
    """
    s = state.settings
    if s.grpc_port == 0:
        return None
    limit = s.max_body_bytes + MAX_MESSAGE_BYTES_SLACK
    server = grpc.aio.server(options=[("grpc.so_reuseport", 1),
                                      ("grpc.max_receive_message_length", limit),
                                      ("grpc.max_send_message_length", 4 * limit)])
    pb_grpc.add_GRPCInferenceServiceServicer_to_server(InferenceServicer(state, version), server)
    server.add_generic_rpc_handlers((health_handler(state),))
    address = f"{s.host}:{s.grpc_port}"
    if s.tls_cert is not None:  # the HTTPS certificate serves gRPC too
        creds = grpc.ssl_server_credentials([(s.tls_key.read_bytes(), s.tls_cert.read_bytes())])
        bound = server.add_secure_port(address, creds)
    else:
        bound = server.add_insecure_port(address)
    if bound == 0:
        raise RuntimeError(f"gRPC: cannot bind {address}")
    await server.start()
    log.info("gRPC (KServe v2 GRPCInferenceService) on %s", address)
    return server


async def stop_grpc(server: Any | None, grace_s: float) -> None:
    """Stop accepting and let calls in flight finish for up to ``grace_s`` seconds."""
    if server is not None:
        await server.stop(grace_s)
