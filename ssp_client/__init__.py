"""A small typed Python client of ssp-serve, standard library only (docs/client.md).

    from ssp_client import Agent, SSPClient

    client = SSPClient("http://127.0.0.1:8000")
    client.wait_ready()
    pred = client.predict([Agent("a", [(0.0, 0.0), (0.4, 0.0), (0.8, 0.1)])])
    print(pred.scenes[0].agents[0].positions)   # 12 [x, y] in metres, 0.4 s apart

Installed with the project (``pip install -e .``); the module has no dependency beyond the
standard library, so it can also be copied next to your own code.
"""

from __future__ import annotations

import http.client
import json
import select
import socket
import ssl
import time
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Agent", "AgentPrediction", "Prediction", "SSPClient", "SSPError", "Scene",
           "ScenePrediction"]

Point = tuple[float, float]
AgentId = str | int

#: How long a request with a body waits for the service's ``100 Continue`` (or its early answer:
#: a 413 for a body over the limit, a 503 when it is busy) before it sends the body anyway.
CONTINUE_WAIT_S = 2.0


@dataclass
class Agent:
    """One observed agent: ``positions`` in metres, oldest first (the last one is "now");
    ``timestamps`` in seconds, one per position, strictly increasing (optional: without them
    the positions are taken 0.4 s apart and the newest 8 are used). ``id``: a string or an
    integer, unique within the scene; the answer carries it back as sent."""

    id: AgentId
    positions: Sequence[Point]
    timestamps: Sequence[float] | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.id, "positions": [[float(x), float(y)]
                                                          for x, y in self.positions]}
        if self.timestamps is not None:
            d["timestamps"] = [float(t) for t in self.timestamps]
        return d


@dataclass
class Scene:
    """The agents seen together. With ``scene_id`` (``GET /v1/scenes``) the positions are in
    that scene's world frame; without, in any metric frame of yours."""

    agents: Sequence[Agent]
    scene_id: str | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"agents": [a.to_json() for a in self.agents]}
        if self.scene_id is not None:
            d["scene_id"] = self.scene_id
        return d


@dataclass
class AgentPrediction:
    """One agent's future: ``positions`` (metres, the first one step after "now"),
    ``confidence`` per step in [0, 1] (None when ``outputs`` left it out), ``source`` ``model``
    or ``fallback`` with a ``reason``; ``warnings``: ``{"type", "msg"}`` for input that looks
    implausible (answered all the same; empty when there is nothing to warn about); ``extra``
    holds any other field the server sent (``covariance``, ``modes``)."""

    id: AgentId
    positions: list[Point]
    confidence: list[float] | None
    source: str
    reason: str | None
    extra: dict[str, Any] = field(default_factory=dict)
    warnings: list[dict[str, str]] = field(default_factory=list)


@dataclass
class ScenePrediction:
    """The answer for one scene, agents in the order sent; ``timing_ms`` per stage."""

    scene_id: str | None
    agents: list[AgentPrediction]
    windows: int
    timing_ms: dict[str, float]

    def by_id(self) -> dict[AgentId, AgentPrediction]:
        return {a.id: a for a in self.agents}


@dataclass
class Prediction:
    """The answer of ``POST /predict``: the model used (name, version, step_s, obs_steps,
    pred_steps), one :class:`ScenePrediction` per scene sent, request timings (ms)."""

    model: dict[str, Any]
    scenes: list[ScenePrediction]
    agent_count: int
    timing_ms: dict[str, float]

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Prediction:
        known = {"id", "positions", "confidence", "source", "reason", "warnings"}
        scenes = [ScenePrediction(
            s.get("scene_id"),
            [AgentPrediction(a["id"], [tuple(p) for p in a["positions"]], a.get("confidence"),
                             a["source"], a.get("reason"),
                             {k: v for k, v in a.items() if k not in known},
                             a.get("warnings") or [])
             for a in s["agents"]],
            s.get("windows", 0), s.get("timing_ms", {})) for s in d["scenes"]]
        return cls(d["model"], scenes, d.get("agent_count", 0), d.get("timing_ms", {}))


class SSPError(Exception):
    """An error answer: ``status`` (HTTP code, 0 = no connection), ``detail`` (the body's
    ``detail``: a string, or FastAPI's list of ``{"loc", "msg", "type"}`` for a 422) and
    ``retry_after`` (seconds, on 503)."""

    def __init__(self, status: int, detail: Any, retry_after: float | None = None) -> None:
        self.status, self.detail, self.retry_after = status, detail, retry_after
        if isinstance(detail, list):  # 422: one "field: reason" per problem
            text = "; ".join(f"{'.'.join(str(x) for x in e.get('loc', []))}: {e.get('msg')}"
                             for e in detail)
        else:
            text = str(detail)
        super().__init__(f"HTTP {status}: {text}" if status else text)


class SSPClient:
    """Blocking client of one ssp-serve instance.

    Args:
        base_url: e.g. ``http://127.0.0.1:8000``.
        timeout_s: socket timeout of one HTTP call (seconds).
        retries: how many times a 503 (queue full, model still loading) or a 429 (the key's
            rate limit) is retried after its ``Retry-After``; other errors raise
            :class:`SSPError` at once.
        api_key: sent as ``Authorization: Bearer <key>`` (a service with a key file).
        ssl_context: for ``https://`` URLs, e.g. ``ssl.create_default_context(cafile=...)``.
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", timeout_s: float = 30.0,
                 retries: int = 3, api_key: str | None = None,
                 ssl_context: ssl.SSLContext | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.timeout_s = timeout_s
        self.retries = retries
        self._api_key = api_key
        self.ssl_context = ssl_context

    def __repr__(self) -> str:  # never the key
        return f"SSPClient({self.base_url!r}, key={'set' if self._api_key else 'none'})"

    # -- transport ---------------------------------------------------------------------------

    def _call(self, method: str, path: str, body: Any = None) -> tuple[bytes, str]:
        data = None if body is None else json.dumps(body).encode()
        for attempt in range(self.retries + 1):
            try:
                status, headers, raw = self._exchange(method, path, data)
            except (OSError, http.client.HTTPException) as e:
                why = getattr(e, "reason", None) or e
                raise SSPError(0, f"cannot reach {self.base_url}: {why}") from None
            if status < 400:
                return raw, headers.get("content-type", "")
            err = _error(status, headers, raw)
            if status not in (429, 503) or attempt == self.retries:
                raise err
            time.sleep(err.retry_after if err.retry_after is not None else 1.0)
        raise AssertionError("unreachable")  # pragma: no cover

    def _exchange(self, method: str, path: str, data: bytes | None
                  ) -> tuple[int, http.client.HTTPMessage, bytes]:
        """One HTTP exchange on a new connection. A body is sent with ``Expect:
        100-continue`` and only once the service says ``100 Continue``: an answer it gives
        before reading the body (413 over the size limit, 503 busy, ...) is read and returned,
        not lost to a connection the service closed while the body was still being sent."""
        url = urllib.parse.urlsplit(self.base_url)
        if url.scheme == "https":
            conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                url.netloc, timeout=self.timeout_s, context=self.ssl_context)
        else:
            conn = http.client.HTTPConnection(url.netloc, timeout=self.timeout_s)
        try:
            conn.putrequest(method, url.path + path, skip_accept_encoding=True)
            conn.putheader("Content-Type", "application/json")
            if self._api_key:
                conn.putheader("Authorization", f"Bearer {self._api_key}")
            if data is not None:
                conn.putheader("Content-Length", str(len(data)))
                if url.scheme == "http":
                    conn.putheader("Expect", "100-continue")
            conn.endheaders()
            if data is not None and (url.scheme != "http" or _continue(conn.sock)):
                try:
                    conn.send(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the service answered and closed early: read its answer below
            r = conn.getresponse()
            return r.status, r.headers, r.read()
        finally:
            conn.close()

    def _json(self, method: str, path: str, body: Any = None) -> Any:
        return json.loads(self._call(method, path, body)[0])

    # -- endpoints ---------------------------------------------------------------------------

    def health(self) -> bool:
        """``GET /healthz``: whether the process answers."""
        try:
            return self._json("GET", "/healthz").get("status") == "ok"
        except SSPError:
            return False

    def ready(self, all_models: bool = False) -> dict[str, Any]:
        """``GET /readyz`` (raises :class:`SSPError` 503 while loading)."""
        return self._json("GET", "/readyz" + ("?all=true" if all_models else ""))

    def wait_ready(self, timeout_s: float = 120.0, all_models: bool = False) -> dict[str, Any]:
        """Poll ``/readyz`` until 200; raises :class:`SSPError` after ``timeout_s`` seconds or
        when loading failed."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return SSPClient(self.base_url, self.timeout_s, 0).ready(all_models)
            except SSPError as e:
                failed = isinstance(e.detail, dict) and e.detail.get("status") == "error"
                if failed or time.monotonic() > deadline:
                    raise
            time.sleep(0.25)

    def models(self) -> dict[str, Any]:
        """``GET /v1/models``: served, loading and not loaded models, and the default."""
        return self._json("GET", "/v1/models")

    def model(self, name: str) -> dict[str, Any]:
        """``GET /v1/models/{name}``: one model's summary and manifest."""
        return self._json("GET", f"/v1/models/{name}")

    def reload(self, models: Sequence[str] | None = None) -> dict[str, Any]:
        """``POST /v1/models/reload``: pick up new or re-exported models and scene bundles."""
        return self._json("POST", "/v1/models/reload",
                          None if models is None else {"models": list(models)})

    def scenes(self) -> list[dict[str, Any]]:
        """``GET /v1/scenes``: every scene bundle (id, window, classes, map legend)."""
        return self._json("GET", "/v1/scenes")["scenes"]

    def scene_map_png(self, scene_id: str) -> bytes:
        """``GET /v1/scenes/{id}/map.png``: the scene's classes as a picture, +y up."""
        return self._call("GET", f"/v1/scenes/{scene_id}/map.png")[0]

    def predict(self, agents: Sequence[Agent], scene_id: str | None = None,
                model: str | None = None, modes: int | None = None,
                outputs: Sequence[str] | None = None) -> Prediction:
        """``POST /predict`` for one scene (see :meth:`predict_scenes`)."""
        return self.predict_scenes([Scene(agents, scene_id)], model, modes, outputs)

    def predict_scenes(self, scenes: Sequence[Scene], model: str | None = None,
                       modes: int | None = None, outputs: Sequence[str] | None = None
                       ) -> Prediction:
        """``POST /predict``: every agent of every scene, one answer each, in order; ``model``
        by name (default: the server's ``SSP_DEFAULT_MODEL``); ``modes``: K weighted modes per
        agent (in each agent's ``extra["modes"]``); ``outputs``: what each agent's answer
        holds (``positions`` and any of ``confidence``, ``covariance``; default all)."""
        body: dict[str, Any] = {"scenes": [s.to_json() for s in scenes]}
        if model is not None:
            body["model"] = model
        if modes is not None:
            body["modes"] = modes
        if outputs is not None:
            body["outputs"] = list(outputs)
        return Prediction.from_json(self._json("POST", "/predict", body))


def _continue(sock: socket.socket) -> bool:
    """After a request head with ``Expect: 100-continue``: whether to send the body. True once
    ``100 Continue`` came (read off the socket) or after :data:`CONTINUE_WAIT_S` without an
    answer (a server that does not know the header); False when a final answer came first."""
    deadline = time.monotonic() + CONTINUE_WAIT_S
    seen = b""
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([sock], [], [], left)[0]:
            return True
        seen = sock.recv(4096, socket.MSG_PEEK)
        if not seen:
            return False  # closed: getresponse() says so
        if not seen.startswith(b"HTTP/1.1 100") and not seen.startswith(b"HTTP/1.0 100") \
                and len(seen) >= 12:
            return False
        end = seen.find(b"\r\n\r\n")
        if len(seen) >= 12 and end >= 0:
            sock.recv(end + 4)  # the interim answer, consumed; the final one follows the body
            return True
        time.sleep(0.001)  # a partial status line: wait for the rest


def _error(status: int, headers: http.client.HTTPMessage, raw: bytes) -> SSPError:
    try:
        body = json.loads(raw)  # {"detail": ...}, or /readyz's {"status", "detail", "models"}
        detail = body["detail"] if set(body) == {"detail"} else body
    except (ValueError, TypeError):
        detail = raw.decode(errors="replace")[:500]
    retry = headers.get("Retry-After")
    return SSPError(status, detail, float(retry) if retry else None)
