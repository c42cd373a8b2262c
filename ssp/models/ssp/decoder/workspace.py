"""Per-thread work buffers of the decoder, reused across calls (fresh large arrays cost page
faults).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np


class _Buffers:
    """Fresh arrays on request (for results that leave the decoder)."""

    def get(self, name: str, n: int, dtype: Any) -> np.ndarray:
        """A flat ``[n]`` array, contents undefined."""
        return np.empty(n, dtype)

    def filled(self, name: str, n: int, dtype: Any, value: float) -> np.ndarray:
        """A flat ``[n]`` array of ``value``; only the indices then passed to :meth:`dirty`
        may be written (without a :meth:`dirty` call, any)."""
        return np.full(n, value, dtype)

    def dirty(self, name: str, idx: list[np.ndarray]) -> None:
        """Declare (before writing) the only flat indices that the caller writes."""


class _Workspace(threading.local, _Buffers):
    """Per-thread flat work arrays reused across decodes (fresh large arrays cost page faults
    that take as long as the work done in them). A :meth:`filled` buffer is kept filled
    between calls by resetting only the indices declared :meth:`dirty`."""

    def __init__(self) -> None:
        self.bufs: dict[str, np.ndarray] = {}
        self.state: dict[str, tuple[float, list[np.ndarray] | None]] = {}

    def _buffer(self, name: str, n: int, dtype: Any) -> tuple[np.ndarray, bool]:
        buf = self.bufs.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = np.empty(max(n, 1 << 16), dtype)
            self.bufs[name] = buf
            return buf, True
        return buf, False

    def get(self, name: str, n: int, dtype: Any) -> np.ndarray:
        return self._buffer(name, n, dtype)[0][:n]

    def filled(self, name: str, n: int, dtype: Any, value: float) -> np.ndarray:
        buf, new = self._buffer(name, n, dtype)
        old_value, dirty = self.state.get(name, (None, None))
        if new or dirty is None or old_value != value:
            buf.fill(value)  # the whole buffer, so that any later prefix is filled too
        else:
            for idx in dirty:
                buf[idx] = value
        self.state[name] = (value, None)  # anything may be written until declared
        return buf[:n]

    def dirty(self, name: str, idx: list[np.ndarray]) -> None:
        self.state[name] = (self.state[name][0], idx)


_WORKSPACE = _Workspace()
