"""``grpc.health.v1.Health/Check`` (the standard gRPC health service, what a Kubernetes
``grpc`` probe calls): SERVING once the default model is loaded and warmed up (as
``/readyz``), else NOT_SERVING. Its two messages are one field each, so they are
encoded here (protobuf wire format) rather than with a generated module: the request's field 1
(``service``, a string) is read, the response is field 1 (``status``, an enum) as a varint.
"""

from __future__ import annotations

from typing import Any

import grpc

SERVICE = "grpc.health.v1.Health"
SERVING, NOT_SERVING = 1, 2


def encode_status(status: int) -> bytes:
    """``HealthCheckResponse{status}`` on the wire (field 1, varint; the values fit a byte)."""
    return bytes((0x08, status))


def decode_service(data: bytes) -> str:
    """``HealthCheckRequest.service`` (field 1, length-delimited), "" when absent."""
    if len(data) >= 2 and data[0] == 0x0A and data[1] < 0x80:
        return data[2:2 + data[1]].decode("utf-8", "replace")
    return ""


def health_handler(state: Any) -> grpc.GenericRpcHandler:
    """The ``Check`` method over the app's registry (``Watch`` answers UNIMPLEMENTED)."""

    async def check(request: bytes, context: Any) -> bytes:
        service = decode_service(request)
        if service not in ("", "inference.GRPCInferenceService"):
            await context.abort(grpc.StatusCode.NOT_FOUND, f"unknown service {service!r}")
        return encode_status(SERVING if state.registry.ready else NOT_SERVING)

    method = grpc.unary_unary_rpc_method_handler(check)  # bytes in, bytes out
    return grpc.method_handlers_generic_handler(SERVICE, {"Check": method})
