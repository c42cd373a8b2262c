"""Who may call what: API keys with scopes, and a token bucket per key.

The key file (``SSP_API_KEYS_FILE``) holds one key per line::

    # name   scopes               sha256 hex of the key
    robots   predict              9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08
    ops      read,admin           60303ae22b998861bce3b28f33eec1be758a213c86c93c076dbe9f558c11c752

Scopes: ``predict`` (``/predict``, ``/v2/.../infer``), ``read`` (``/v1/models``, ``/v1/scenes``,
the ``/v2`` metadata; ``/metrics`` with ``SSP_METRICS_AUTH=true``), ``admin`` (``POST
/v1/models/reload``). A key arrives as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``;
its SHA-256 is compared with every stored hash in constant time (:func:`hmac.compare_digest`),
so neither the key nor which hash matched shows in the time taken. Keys are never logged or
echoed: the log and the metrics name the key's ``name`` only.

This module knows no web framework: :mod:`app.dependencies` turns its answers into 401 / 403 /
429 responses, so another front end (gRPC) can use the same rules.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)
audit_log = logging.getLogger("app.audit")

SCOPES = ("predict", "read", "admin")
ANONYMOUS = "anonymous"  # the caller's name without a key file
OTHER = "other"  # a metric label for names no longer in the file
_HEX64 = re.compile(r"[0-9a-f]{64}")
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class KeyFileError(ValueError):
    """The key file cannot be used; names the file, the line and the reason."""


class AuthError(Exception):
    """A refused call: ``status`` 401 (no or unknown key), 403 (scope missing) or 429 (the
    caller's rate limit; ``retry_after_s`` then says when to come back)."""

    def __init__(self, status: int, message: str, name: str | None = None,
                 retry_after_s: int | None = None) -> None:
        super().__init__(message)
        self.status, self.message, self.name = status, message, name
        self.retry_after_s = retry_after_s


@dataclass(frozen=True)
class ApiKey:
    name: str
    scopes: frozenset[str]
    digest: bytes  # sha256 of the key


def parse_key_file(text: str, source: str = "key file") -> list[ApiKey]:
    """The keys of a key file's text (see the module docstring).

    Raises:
        KeyFileError: a malformed line (names the line and what is wrong), a repeated name.
    """
    keys: list[ApiKey] = []
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        where = f"{source}, line {no}"
        if len(parts) != 3:
            raise KeyFileError(f"{where}: expected '<name> <scopes> <sha256 hex>', "
                               f"got {len(parts)} fields")
        name, scopes, digest = parts
        if not _NAME.fullmatch(name) or name in (ANONYMOUS, OTHER):
            raise KeyFileError(f"{where}: name {name!r} must be 1-64 letters, digits, '_', "
                               f"'.' or '-' and not {ANONYMOUS!r} or {OTHER!r}")
        got = set(scopes.split(","))
        if not got or not got <= set(SCOPES):
            raise KeyFileError(f"{where}: scopes {scopes!r}: comma-separated from "
                               f"{', '.join(SCOPES)}")
        if not _HEX64.fullmatch(digest.lower()):
            raise KeyFileError(f"{where}: the third field must be the key's sha256 as 64 hex "
                               f"digits (the key itself does not belong in the file)")
        if any(k.name == name for k in keys):
            raise KeyFileError(f"{where}: name {name!r} appears twice")
        keys.append(ApiKey(name, frozenset(got), bytes.fromhex(digest.lower())))
    return keys


def key_digest(key: str) -> str:
    """The sha256 hex of a key, what the key file holds (``python -m app.auth KEY``)."""
    return hashlib.sha256(key.encode()).hexdigest()


def presented_key(authorization: str | None, x_api_key: str | None) -> str | None:
    """The key a request carries, or None: ``Authorization: Bearer <key>`` or ``X-API-Key``."""
    if authorization:
        scheme, _, value = authorization.strip().partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    if x_api_key and x_api_key.strip():
        return x_api_key.strip()
    return None


class KeyStore:
    """The keys of ``path`` (None: no key file, every call allowed as ``anonymous``), read
    again by :meth:`reload` (SIGHUP, ``POST /v1/models/reload``) and, at most every
    ``check_every_s``, when the file's modification time, size or inode changed (a Kubernetes
    Secret volume updated in place: rotation without a restart)."""

    def __init__(self, path: Path | None, check_every_s: float = 5.0) -> None:
        self.path = path
        self.check_every_s = check_every_s
        self._keys: list[ApiKey] = []
        self._lock = threading.Lock()
        self._stamp: tuple[float, int, int] | None = None
        self._checked = time.monotonic()
        if path is not None:
            self.reload()

    def _file_stamp(self) -> tuple[float, int, int] | None:
        try:
            st = self.path.stat()  # type: ignore[union-attr]
        except OSError:
            return None
        return (st.st_mtime, st.st_size, st.st_ino)

    def _refresh_if_changed(self) -> None:
        now = time.monotonic()
        if now - self._checked < self.check_every_s:
            return
        self._checked = now
        if self._file_stamp() != self._stamp:
            try:
                self.reload()
            except KeyFileError as e:  # the old keys stay; said once per change
                self._stamp = self._file_stamp()
                log.error("key file changed but not reloaded, the old keys stay: %s", e)

    @property
    def enabled(self) -> bool:
        return self.path is not None

    @property
    def names(self) -> list[str]:
        with self._lock:
            return [k.name for k in self._keys]

    def reload(self) -> int:
        """Read the file again; returns the number of keys. A bad file keeps the old keys.

        Raises:
            KeyFileError: the file is missing, unreadable or malformed.
        """
        assert self.path is not None
        stamp = self._file_stamp()
        try:
            text = self.path.read_text()
        except OSError as e:
            raise KeyFileError(f"{self.path}: cannot read the key file: {e.strerror}") from None
        keys = parse_key_file(text, str(self.path))
        with self._lock:
            self._keys = keys
            self._stamp = stamp
        log.info("API keys: %d read from %s (%s)", len(keys), self.path,
                 ", ".join(k.name for k in keys) or "none")
        return len(keys)

    def identify(self, key: str | None) -> ApiKey | None:
        """The stored key whose hash equals ``key``'s, comparing with every stored hash."""
        if key is None:
            return None
        digest = hashlib.sha256(key.encode()).digest()
        with self._lock:
            keys = list(self._keys)
        found = None
        for k in keys:  # no early exit: the time does not tell which one matched
            if hmac.compare_digest(k.digest, digest):
                found = k
        return found

    def authorize(self, key: str | None, scope: str) -> str:
        """The caller's name if ``key`` may use ``scope``.

        Raises:
            AuthError: 401 without a key or with an unknown one, 403 without the scope.
        """
        if not self.enabled:
            return ANONYMOUS
        self._refresh_if_changed()
        if key is None:
            raise AuthError(401, "an API key is required: send 'Authorization: Bearer <key>' "
                                 "or 'X-API-Key: <key>'")
        k = self.identify(key)
        if k is None:
            raise AuthError(401, "unknown API key")
        if scope not in k.scopes:
            raise AuthError(403, f"key {k.name!r} lacks the {scope!r} scope "
                                 f"(it has {', '.join(sorted(k.scopes))})", k.name)
        return k.name


# -- rate limits ---------------------------------------------------------------------------

@dataclass
class _Bucket:
    capacity: float
    rate: float
    tokens: float
    t: float

    def take(self, n: float, now: float) -> float:
        """Take ``n`` tokens; 0.0 if taken, else the seconds until they would be there."""
        self.tokens = min(self.capacity, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= n:
            self.tokens -= n
            return 0.0
        return (n - self.tokens) / self.rate


@dataclass
class RateLimiter:
    """A token bucket per caller name for requests and one for agents (per second; 0: no
    limit). Each bucket holds one second's worth, the agents' at least ``min_agent_burst``
    (a request of the largest allowed size must be able to pass)."""

    requests_per_s: float = 0.0
    agents_per_s: float = 0.0
    min_agent_burst: int = 1
    clock: object = time.monotonic
    _buckets: dict[tuple[str, str], _Bucket] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def parse(cls, spec: str, min_agent_burst: int = 1) -> RateLimiter:
        """``"<requests per s>[,<agents per s>]"`` (``SSP_RATE_LIMIT``; empty: no limit).

        Raises:
            ValueError: not one or two non-negative numbers.
        """
        parts = [p.strip() for p in spec.split(",")] if spec.strip() else []
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = [-1.0]
        if len(vals) > 2 or any(not math.isfinite(v) or v < 0 for v in vals):
            raise ValueError(f"SSP_RATE_LIMIT={spec!r}: expected '<requests per second>' or "
                             f"'<requests per second>,<agents per second>', each >= 0")
        vals += [0.0] * (2 - len(vals))
        return cls(vals[0], vals[1], max(1, int(min_agent_burst)))

    @property
    def enabled(self) -> bool:
        return self.requests_per_s > 0 or self.agents_per_s > 0

    def _take(self, name: str, kind: str, rate: float, burst: float, n: float) -> float:
        if rate <= 0:
            return 0.0
        now = self.clock()  # type: ignore[operator]
        with self._lock:
            b = self._buckets.get((name, kind))
            if b is None:
                b = self._buckets[(name, kind)] = _Bucket(burst, rate, burst, now)
            return b.take(n, now)

    def take_request(self, name: str) -> float:
        """0.0 if ``name`` may send one more request now, else the seconds to wait."""
        return self._take(name, "requests", self.requests_per_s,
                          max(1.0, self.requests_per_s), 1.0)

    def take_agents(self, name: str, n: int) -> float:
        """0.0 if ``name`` may have ``n`` more agents predicted now, else the seconds to wait."""
        return self._take(name, "agents", self.agents_per_s,
                          max(float(self.min_agent_burst), self.agents_per_s), float(n))


def rate_limited(name: str, limit: str, wait_s: float, keys: KeyStore) -> AuthError:
    """The 429 of caller ``name`` over its ``limit`` bucket, counted by key name."""
    from app import metrics  # lazily: app.settings imports this module in the launcher,
    # which must not import prometheus-client (app/__main__.py)

    metrics.RATE_LIMITED.labels(key=metric_name(name, keys.names), limit=limit).inc()
    retry = max(1, math.ceil(wait_s))
    return AuthError(429, f"rate limit of {name!r} reached ({limit} per second): retry in "
                          f"{retry} s", name, retry)


def admit(keys: KeyStore, limiter: RateLimiter, key: str | None, scope: str, where: str
          ) -> str:
    """The caller's name if ``key`` may use ``scope`` now, one request taken from its bucket;
    a refusal is counted and, for 401 / 403, written to the audit log (``where``: the method
    and route, or the gRPC method). What every front end calls.

    Raises:
        AuthError: 401, 403 or 429.
    """
    from app import metrics

    try:
        name = keys.authorize(key, scope)
    except AuthError as e:
        metrics.AUTH_REFUSED.labels(code=str(e.status)).inc()
        audit_log.info("key=%s %s status=%d scope=%s", e.name or "-", where, e.status, scope)
        raise
    wait = limiter.take_request(name)
    if wait > 0:
        raise rate_limited(name, "requests", wait, keys)
    return name


def metric_name(name: str, known: list[str]) -> str:
    """The bounded label of a caller: its name if in the file, ``anonymous``, else ``other``."""
    return name if name == ANONYMOUS or name in known else OTHER


if __name__ == "__main__":  # python -m app.auth KEY: the line's third field
    import sys

    for k in sys.argv[1:]:
        print(key_digest(k))
