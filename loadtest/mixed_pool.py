"""The request pool of ``loadtest/mixed_run.py`` and how one of its requests is sent and read.

Three kinds of request: ``json`` (``POST /predict``, 1-4 scenes), ``binary`` (``POST
/v2/models/{m}/infer``, one scene, positions FP32 and every output binary) and ``grpc``
(``ModelInfer`` of the KServe v2 gRPC service, one scene, positions as ``raw_input_contents``,
every output raw). A :class:`Transport` is one user's connections: a keep-alive HTTP connection
and, for ``grpc`` requests, one long-lived gRPC channel.
"""

from __future__ import annotations

import http.client
import json
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import payloads

KINDS = ("json", "binary", "grpc")
# gRPC status -> the HTTP status the run counts it as: the inverse of the service's mapping
# (app.grpc_front.servicer.CODES), RESOURCE_EXHAUSTED (its 413 and 429) counted as shed, like 503
GRPC_AS_HTTP = {"OK": 200, "UNAVAILABLE": 503, "RESOURCE_EXHAUSTED": 503,
                "INVALID_ARGUMENT": 400, "UNAUTHENTICATED": 401, "PERMISSION_DENIED": 403,
                "NOT_FOUND": 404, "DEADLINE_EXCEEDED": 504}


@dataclass
class MixedRequest:
    """One request of the pool (``url``: the HTTP path, or the model name for ``grpc``, whose
    ``body`` is a serialised ``ModelInferRequest``)."""

    kind: str  # one of KINDS
    model: str
    agents: int  # over all scenes
    scenes: int
    url: str
    body: bytes
    headers: dict[str, str]


def log_uniform(rng: random.Random, hi: int) -> int:
    """An integer in ``1..hi`` whose logarithm is uniform."""
    return min(hi, max(1, int(math.exp(rng.uniform(0.0, math.log(hi + 1))))))


def grpc_body(model: str, agents: int, seed: int, windows: tuple[np.ndarray, ...] | None
              ) -> bytes:
    """A serialised ``ModelInferRequest``: the agents of :func:`payloads.binary_infer_body`
    with the same seed, positions FP32 ``[n, 8, 2]`` as raw input contents."""
    from tritonclient.grpc import service_pb2 as pb

    tracks = np.round(payloads.build_agents(agents, seed=seed, windows=windows), 3)
    req = pb.ModelInferRequest(model_name=model)
    req.inputs.add(name="positions", datatype="FP32", shape=list(tracks.shape))
    req.raw_input_contents.append(np.ascontiguousarray(tracks, dtype="<f4").tobytes())
    return req.SerializeToString()


def build_pool(n: int, models: Sequence[str], infer_models: Sequence[str],
               infer_shares: tuple[float, float], max_agents: int, seed: int,
               windows: tuple[np.ndarray, ...] | None = None) -> list[MixedRequest]:
    """``n`` seeded requests: ``infer_shares`` = (binary, grpc) shares of one-scene infers of
    ``infer_models``, the rest ``POST /predict`` of ``models`` with 1-4 scenes; every scene's
    agent count log-uniform in ``1..max_agents``, each JSON scene at its own place."""
    rng = random.Random(seed)
    pool: list[MixedRequest] = []
    for k in range(n):
        u = rng.random()
        if infer_models and u < sum(infer_shares):
            model = rng.choice(list(infer_models))
            agents = log_uniform(rng, max_agents)
            if u < infer_shares[0]:
                body, hlen = payloads.binary_infer_body(agents, seed=seed + k, windows=windows)
                pool.append(MixedRequest("binary", model, agents, 1,
                                         f"/v2/models/{model}/infer", body,
                                         {"content-type": "application/octet-stream",
                                          "Inference-Header-Content-Length": str(hlen)}))
            else:
                pool.append(MixedRequest("grpc", model, agents, 1, model,
                                         grpc_body(model, agents, seed + k, windows), {}))
            continue
        model = rng.choice(list(models))
        scenes = []
        for s in range(rng.randint(1, 4)):
            count = log_uniform(rng, max_agents)
            centre = (rng.uniform(-500, 500), rng.uniform(-500, 500))
            tracks = payloads.build_agents(count, seed=seed + 7919 * k + s, windows=windows,
                                           centre=centre)
            scenes.append({"agents": [{"id": str(i), "positions": p}
                                      for i, p in enumerate(np.round(tracks, 3).tolist())]})
        body = payloads.encode({"model": model, "scenes": scenes})
        pool.append(MixedRequest("json", model, sum(len(s["agents"]) for s in scenes),
                                 len(scenes), "/predict", body,
                                 {"content-type": "application/json"}))
    return pool


class Transport:
    """One user's connections to the service: HTTP on ``port``, gRPC on ``grpc_port`` (opened
    on the first ``grpc`` request)."""

    def __init__(self, host: str, port: int, grpc_port: int = 0) -> None:
        self.host, self.port, self.grpc_port = host, port, grpc_port
        self.conn = http.client.HTTPConnection(host, port, timeout=120)
        self._channel: Any = None
        self._stub: Any = None

    def send(self, req: MixedRequest) -> tuple[int, bool, bytes, dict[str, str]]:
        """``(status, has Retry-After, body, headers)`` of one call; a gRPC call's status is
        its code as :data:`GRPC_AS_HTTP` counts it, its body the serialised response.

        Raises:
            OSError, http.client.HTTPException: the HTTP connection failed (reopened for the
                next call).
        """
        if req.kind == "grpc":
            return self._grpc(req)
        try:
            self.conn.request("POST", req.url, body=req.body, headers=req.headers)
            resp = self.conn.getresponse()
            data = resp.read()
        except (OSError, http.client.HTTPException):
            self.conn.close()
            self.conn = http.client.HTTPConnection(self.host, self.port, timeout=120)
            raise
        return (resp.status, resp.getheader("Retry-After") is not None, data,
                {k.lower(): v for k, v in resp.getheaders()})

    def _grpc(self, req: MixedRequest) -> tuple[int, bool, bytes, dict[str, str]]:
        import grpc
        from tritonclient.grpc import service_pb2 as pb
        from tritonclient.grpc import service_pb2_grpc as pb_grpc

        if self._stub is None:
            self._channel = grpc.insecure_channel(
                f"{self.host}:{self.grpc_port}",
                options=[("grpc.max_receive_message_length", 64 * 2**20)])
            self._stub = pb_grpc.GRPCInferenceServiceStub(self._channel)
        try:
            resp = self._stub.ModelInfer(pb.ModelInferRequest.FromString(req.body), timeout=120)
        except grpc.RpcError as e:
            code = e.code().name
            return GRPC_AS_HTTP.get(code, 500), code == "UNAVAILABLE", b"", {}
        return 200, False, resp.SerializeToString(), {}

    def close(self) -> None:
        self.conn.close()
        if self._channel is not None:
            self._channel.close()


def answer_arrays(req: MixedRequest, body: bytes, headers: dict[str, str]
                  ) -> tuple[np.ndarray, list[str]]:
    """``(positions [A, steps, 2], sources)`` of every agent of an answer, in order."""
    if req.kind == "json":
        ans = json.loads(body)
        agents = [a for s in ans["scenes"] for a in s["agents"]]
        return np.asarray([a["positions"] for a in agents]), [a["source"] for a in agents]
    if req.kind == "grpc":
        from tritonclient.grpc import service_pb2 as pb

        resp = pb.ModelInferResponse.FromString(body)
        raw = {o.name: (o, c) for o, c in zip(resp.outputs, resp.raw_output_contents,
                                             strict=True)}
        out, blob = raw["positions"]
        positions = np.frombuffer(blob, "<f4").reshape(list(out.shape)).astype(np.float64)
        fallback = np.frombuffer(raw["fallback"][1], np.bool_)
    else:
        from tritonclient.http import InferResult

        hlen = headers.get("inference-header-content-length")
        res = InferResult.from_response_body(body, header_length=int(hlen) if hlen else None)
        positions = res.as_numpy("positions").astype(np.float64)
        fallback = res.as_numpy("fallback").reshape(-1)
    return positions, ["fallback" if f else "model" for f in fallback]
