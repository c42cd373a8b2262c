"""Occupancy rasteriser: tracks -> one binary map per observed step, each agent a diamond.

Each agent at pixel coords ``(u, v)`` occupies the pixels ``(col, row)`` with
``|col - floor(u)| + |row - floor(v)| <= radius`` (radius 10 px = 1 m, as in the paper).
Implementation: one scatter of the agents' pixels into padded canvases, then a single
OpenCV dilation with the diamond kernel over all steps at once (no per-agent Python loop).
The canvases are padded by ``radius`` so agents just outside the window still draw the part of
their diamond that falls inside it.
"""

from __future__ import annotations

import cv2
import numpy as np

from ssp.core.geometry import DEFAULT_SPEC, RasterSpec


def diamond_kernel(radius: int) -> np.ndarray:
    """``[2r+1, 2r+1]`` uint8 kernel, 1 where ``|dx| + |dy| <= r``."""
    r = np.arange(-radius, radius + 1)
    return (np.abs(r[:, None]) + np.abs(r[None, :]) <= radius).astype(np.uint8)


_KERNELS: dict[int, np.ndarray] = {}


def rasterize(tracks_px: np.ndarray, spec: RasterSpec = DEFAULT_SPEC) -> np.ndarray:
    """Draw tracks as binary occupancy maps.

    Args:
        tracks_px: ``[N, T, 2]`` continuous pixel coords ``(u, v)`` of N agents over T steps;
            NaN where an agent is absent at a step.
        spec: raster description (size, diamond radius).

    Returns:
        ``[T, size, size]`` uint8 maps indexed ``[t, row=v, col=u]``, 1 = occupied.
    """
    tracks_px = np.asarray(tracks_px, dtype=np.float64)
    if tracks_px.ndim != 3 or tracks_px.shape[-1] != 2:
        raise ValueError(f"tracks_px must be [N, T, 2], got {tracks_px.shape}")
    n, t_steps, _ = tracks_px.shape
    size, r = spec.size, spec.diamond_radius
    padded = size + 2 * r
    # Stack the T padded canvases vertically: a dilation leaks at most r rows into the
    # neighbour's padding, which is cropped away.
    canvas = np.zeros((t_steps * padded, padded), dtype=np.uint8)
    if n:
        with np.errstate(invalid="ignore"):
            ij = np.floor(tracks_px).astype(np.int64) + r  # [N, T, 2] (col, row) in padded
        col, row = ij[..., 0], ij[..., 1]
        fin = np.isfinite(tracks_px)
        # per coordinate, not .all(-1) (a reduction over an axis of 2 costs ~15x more); as
        # unsigned, a negative index is beyond the canvas too: one comparison per coordinate
        ok = (fin[..., 0] & fin[..., 1] & (col.view(np.uint64) < padded)
              & (row.view(np.uint64) < padded))
        at = (np.arange(t_steps)[None, :] * padded + row) * padded + col  # [N, T] flat index
        canvas.reshape(-1)[at[ok]] = 1
        kernel = _KERNELS.get(r)
        if kernel is None:
            kernel = _KERNELS[r] = diamond_kernel(r)
        canvas = cv2.dilate(canvas, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    maps = canvas.reshape(t_steps, padded, padded)[:, r:r + size, r:r + size]
    return np.ascontiguousarray(maps)


def rasterize_reference(tracks_px: np.ndarray, spec: RasterSpec = DEFAULT_SPEC) -> np.ndarray:
    """Brute-force reference for :func:`rasterize` (tests only): per pixel, per agent."""
    tracks_px = np.asarray(tracks_px, dtype=np.float64)
    n, t_steps, _ = tracks_px.shape
    rows, cols = np.mgrid[0:spec.size, 0:spec.size]
    out = np.zeros((t_steps, spec.size, spec.size), dtype=np.uint8)
    for t in range(t_steps):
        for a in range(n):
            u, v = tracks_px[a, t]
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            d = np.abs(cols - np.floor(u)) + np.abs(rows - np.floor(v))
            out[t][d <= spec.diamond_radius] = 1
    return out
