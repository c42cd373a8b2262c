"""Covering agents with raster windows: the placement the service uses for a request without a
``scene_id`` (``app.pipeline``), and the one training and evaluation use for scenes without a map
(:mod:`ssp.data.opentraj`), so both place windows the same way.

:func:`plan_windows` covers the agents' last positions with 25.6 m windows: one window centred
on all of them when they fit inside it with ``margin_m`` to spare (agents move up to ~6 m in
4.8 s), otherwise a grid of overlapping windows over their bounding box, each agent assigned
to the window where it is most central (smallest Chebyshev distance to the window centre).
Empty windows are dropped, so the number of windows grows with the area covered by people, not
with their number. :func:`window_members` then lists, per window, every agent drawn in it:
its assigned agents plus neighbours whose history touches the window (context for the social
interaction; their predictions come from their own window).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ssp.core.geometry import RasterSpec, Window

#: Distance kept between an agent and the edge of its window (m), the service's default
#: (``app.settings.Settings.window_margin_m``).
DEFAULT_MARGIN_M = 3.0


class TooManyWindows(ValueError):
    """The agents of one request are spread over more windows than allowed."""

    def __init__(self, needed: int, limit: int) -> None:
        super().__init__(f"agents are spread over an area needing {needed} windows of 25.6 m; "
                         f"the limit is {limit}")
        self.needed = needed
        self.limit = limit



@dataclass
class WindowPlan:
    """Windows covering a set of agents.

    Attributes:
        windows: the raster windows, in a deterministic order.
        assign: ``[N]`` index of the window each agent is predicted from.
    """

    windows: list[Window]
    assign: np.ndarray


def plan_windows(last_m: np.ndarray, spec: RasterSpec, margin_m: float,
                 max_windows: int | None = None) -> WindowPlan:
    """Cover agents (their last positions) with raster windows (see module docstring).

    Args:
        last_m: ``[N, 2]`` finite last positions in metres.
        spec: raster spec of the model (window side ``spec.extent_m``).
        margin_m: distance kept between every agent and the edge of its window.
        max_windows: raise :class:`TooManyWindows` beyond this many windows.

    Returns:
        :class:`WindowPlan`; every agent lies inside its window shrunk by ``margin_m``.
    """
    pts = np.asarray(last_m, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    if n == 0:
        return WindowPlan([], np.zeros(0, np.int64))
    inner = spec.extent_m - 2.0 * margin_m
    if inner <= 0:
        raise ValueError(f"margin {margin_m} m leaves no room in a {spec.extent_m} m window")
    x, y = pts[:, 0], pts[:, 1]  # per column: a reduction to [2] runs row by row
    lo, hi = np.array([x.min(), y.min()]), np.array([x.max(), y.max()])
    span = hi - lo
    if np.all(span <= inner):
        return WindowPlan([Window.centered((lo + hi) / 2.0, spec)], np.zeros(n, np.int64))
    counts = np.maximum(np.ceil(span / inner), 1).astype(np.int64)  # cells per axis
    cell = np.where(span > 0, span / counts, inner)
    ij = np.clip(np.floor((pts - lo) / cell).astype(np.int64), 0, counts - 1)
    key = ij[:, 0] * counts[1] + ij[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    if max_windows is not None and len(uniq) > max_windows:
        raise TooManyWindows(len(uniq), max_windows)
    # Centre each non-empty cell's window on its agents (their box is at most one cell wide).
    centres = np.empty((len(uniq), 2))
    for w in range(len(uniq)):
        p = pts[inv == w]
        centres[w] = (p.min(0) + p.max(0)) / 2.0
    # Each agent goes to the window where it is most central; it was within inner/2 of its own
    # cell's centre, so it is still within inner/2 (inside the margin) of the chosen one.
    cheb = np.maximum(np.abs(x[:, None] - centres[None, :, 0]),
                      np.abs(y[:, None] - centres[None, :, 1]))  # [N, W] Chebyshev
    assign = np.argmin(cheb, axis=1)
    used, assign = np.unique(assign, return_inverse=True)
    windows = [Window.centered(centres[w], spec) for w in used]
    return WindowPlan(windows, assign.astype(np.int64))


def window_members(window: Window, tracks_m: np.ndarray, assigned: np.ndarray) -> np.ndarray:
    """Agents drawn in ``window``: the assigned ones first, then neighbours touching it.

    Args:
        window: the raster window.
        tracks_m: ``[N, T, 2]`` histories (NaN = missing).
        assigned: ``[N]`` bool, agents predicted from this window.

    Returns:
        ``[M]`` int agent indices, assigned agents first (in request order), then the others.
    """
    if assigned.all():  # one window for the scene: no neighbour left to add
        return np.arange(len(assigned), dtype=np.int64)
    r_m = window.spec.diamond_radius * window.spec.resolution
    lo = window.origin - r_m
    hi = window.origin + window.spec.extent_m + r_m
    x, y = tracks_m[..., 0], tracks_m[..., 1]  # per coordinate: no reduction over an axis of 2
    inside = ((x >= lo[0]) & (x < hi[0]) & (y >= lo[1]) & (y < hi[1])).any(-1)
    others = np.nonzero(inside & ~assigned)[0]
    return np.concatenate([np.nonzero(assigned)[0], others]).astype(np.int64)
