"""Helpers shared by the bench scripts (run them as ``python bench/<script>.py``)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in ms over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def walker_tracks(n: int, seed: int = 0) -> np.ndarray:
    """``[N, 20, 2]`` pixel tracks: uniform starts, 0.5-1.5 m/s, straight lines."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(20, 236, (n, 2))
    speed = rng.uniform(0.5, 1.5, n) * 0.4 / 0.1  # px per 0.4 s step
    ang = rng.uniform(0, 2 * np.pi, n)
    vel = np.stack([np.cos(ang), np.sin(ang)], -1) * speed[:, None]
    return start[:, None] + vel[:, None] * np.arange(-7, 13)[None, :, None]
