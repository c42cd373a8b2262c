"""Helpers on observed tracks ``[N, T, 2]`` (metres or pixels; NaN where a step is missing)."""

from __future__ import annotations

import numpy as np


def last_two(tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Last observed position and the one observed before it, per agent.

    Args:
        tracks: ``[N, T, 2]`` with NaN gaps.

    Returns:
        ``(last [N, 2], prev [N, 2])``; ``prev`` is NaN when there is only one observation.
        ``prev`` is divided back to a one-step displacement when the previous observation is
        several steps earlier, so ``last - prev`` is always a per-step velocity.
    """
    n, t_steps, _ = tracks.shape
    ok = np.isfinite(tracks).all(-1)
    idx = np.arange(t_steps)[None, :]
    last_i = np.where(ok, idx, -1).max(1)
    masked = np.where(ok & (idx < last_i[:, None]), idx, -1)
    prev_i = masked.max(1)
    ar = np.arange(n)
    last = np.where((last_i >= 0)[:, None], tracks[ar, np.maximum(last_i, 0)], np.nan)
    prev_raw = np.where((prev_i >= 0)[:, None], tracks[ar, np.maximum(prev_i, 0)], np.nan)
    gap = np.maximum(last_i - prev_i, 1)[:, None]
    prev = last - (last - prev_raw) / gap
    return last, prev
