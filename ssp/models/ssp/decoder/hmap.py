"""Votes, the H map (Eq. 1: ``H = sum p N(mu, sigma^2 I)``, a bilinear scatter and a Gaussian
blur) and its peaks (non-maximum suppression, sub-pixel Gaussian fit): steps 1-3 of the
package docstring, for one step on the full image.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from ssp.models.ssp.fields import LOCALIZATION, FieldMeta

_TINY = float(np.finfo(np.float32).tiny)  # a zero-H pixel is never a peak


_DEDUP_PER_PX = 1024  # peaks closer than this grid (same 1/1024 px square) are merged


def blur_radius(sigma: float) -> int:
    """Radius (px) of the Gaussian kernel used for H: ``ceil(4 sigma)`` (9 taps for sigma 1)."""
    return max(1, math.ceil(4.0 * float(sigma) - 1e-9))


@functools.lru_cache(maxsize=16)
def _gaussian_kernel(sigma: float) -> np.ndarray:
    return cv2.getGaussianKernel(2 * blur_radius(sigma) + 1, sigma, ktype=cv2.CV_32F)


def _blur(h: np.ndarray, sigma: float, dst: np.ndarray | None = None) -> np.ndarray:
    """Gaussian blur with zeros outside (``cv2.GaussianBlur`` with a ``2 * blur_radius + 1``
    kernel, as a separable filter: the same values, faster)."""
    k = _gaussian_kernel(float(sigma))
    return cv2.sepFilter2D(h, -1, k, k, dst=dst, borderType=cv2.BORDER_CONSTANT)


def accumulate_h(votes_px: np.ndarray, weights: np.ndarray, size: int, sigma: float
                 ) -> np.ndarray:
    """Eq. 1 for one step: ``[size, size]`` float32 ``H = sum_k w_k N(votes_k, sigma^2 I)``.

    Args:
        votes_px: ``[K, 2]`` continuous pixel coords ``(u, v)``; scatter weight falling outside
            the image is dropped.
        weights: ``[K]`` vote weights (confidences).
    """
    v = np.asarray(votes_px, np.float64).reshape(-1, 2)
    w = np.asarray(weights, np.float64).reshape(-1)
    x, y = v[:, 0] - 0.5, v[:, 1] - 0.5  # pixel i has its centre at i + 0.5
    fx0, fy0 = np.floor(x), np.floor(y)
    ok = (fx0 >= -1) & (fx0 <= size - 1) & (fy0 >= -1) & (fy0 <= size - 1)
    x, y, fx0, fy0, w = x[ok], y[ok], fx0[ok], fy0[ok], w[ok]
    fx, fy = x - fx0, y - fy0
    x0, y0 = fx0.astype(np.intp), fy0.astype(np.intp)
    h = np.zeros((size + 2, size + 2), np.float64)  # one dump pixel on each side
    for ddx, ddy, wc in ((0, 0, (1 - fx) * (1 - fy) * w), (1, 0, fx * (1 - fy) * w),
                         (0, 1, (1 - fx) * fy * w), (1, 1, fx * fy * w)):
        np.add.at(h, (y0 + ddy + 1, x0 + ddx + 1), wc)
    h = h[1:-1, 1:-1].astype(np.float32)
    return _blur(h, sigma)


def find_peaks(h: np.ndarray, threshold: float, nms_radius: int) -> np.ndarray:
    """Threshold + 2-D NMS. Returns ``[P, 2]`` int (col, row) of the peaks, raster order."""
    k = 2 * nms_radius + 1
    hmax = cv2.dilate(h, np.ones((k, k), np.uint8))
    rows, cols = np.nonzero((h >= hmax) & (h > np.float32(max(threshold, _TINY))))
    return np.stack([cols, rows], axis=-1)


def refine_offsets(c0: np.ndarray, left: np.ndarray, right: np.ndarray, up: np.ndarray,
                   down: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel offsets (in [-0.5, 0.5] px) of peaks from H at the peak and its 4 neighbours.

    A parabola through ``log H`` per axis (exact for a Gaussian). All inputs ``[P]`` float32.
    """
    c0, lx, rx, uy, dy = np.log(np.maximum(np.stack([c0, left, right, up, down]),
                                           np.float32(1e-12)))
    den_x, den_y = lx - 2 * c0 + rx, uy - 2 * c0 + dy
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = np.where(den_x < 0, 0.5 * (lx - rx) / den_x, 0.0)
        oy = np.where(den_y < 0, 0.5 * (uy - dy) / den_y, 0.0)
    return np.clip(ox, -0.5, 0.5), np.clip(oy, -0.5, 0.5)


def _votes(loc: np.ndarray, stride: int, threshold: float, meta: FieldMeta = LOCALIZATION
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``loc [T, C, g, g]`` float32 (channels as ``meta`` says) -> votes of all steps:
    (u ``[K]`` float64 px, v, weight ``[K]`` float32, step ``[K]``)."""
    n_ch, g = loc.shape[1], loc.shape[-1]
    n_cell = g * g
    nz = np.flatnonzero(loc[:, meta.confidence] > np.float32(threshold))
    st = nz // n_cell
    cell = nz - st * n_cell
    flat = loc.reshape(-1)
    src = nz + st * ((n_ch - 1) * n_cell)  # channel 0 of (step, cell)
    vx = (cell % g + 0.5 + flat.take(src + meta.index("dx") * n_cell)) * stride
    vy = (cell // g + 0.5 + flat.take(src + meta.index("dy") * n_cell)) * stride
    return vx, vy, flat.take(src + meta.confidence * n_cell), st
