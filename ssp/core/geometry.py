"""Raster geometry: where the 256x256 occupancy window sits in the world, and exact transforms.

Conventions (used everywhere in the project):

* World coordinates are metres on the ground plane, ``(x, y)``.
* Pixel coordinates ``(u, v)`` are continuous: ``u = (x - x0) / resolution``,
  ``v = (y - y0) / resolution``, where ``(x0, y0)`` is the window's origin corner.
  Pixel ``(col=i, row=j)`` covers ``u in [i, i+1)``, ``v in [j, j+1)``; its centre is ``i + 0.5``.
* Raster arrays are indexed ``[row, col] = [v, u]``: rows run along +y, columns along +x
  (no image-style flip; previews flip for display only).
* Field cells are ``stride`` pixels wide: cell coordinates are ``c = u / stride``; cell ``k``
  covers ``c in [k, k+1)`` and has its centre at ``k + 0.5``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RasterSpec:
    """Size and resolution of the occupancy raster and of the fields computed on it.

    Attributes:
        size: pixels per side of the square raster (256).
        resolution: metres per pixel (0.1 m, so the window is 25.6 m wide).
        field_stride: pixels per field cell (4, so fields are 64x64).
        diamond_radius: Manhattan radius, in pixels, of the diamond drawn per agent (10).
    """

    size: int = 256
    resolution: float = 0.1
    field_stride: int = 4
    diamond_radius: int = 10

    def __post_init__(self) -> None:
        if self.size % self.field_stride:
            raise ValueError("size must be a multiple of field_stride")

    @property
    def field_size(self) -> int:
        """Cells per side of a field (64)."""
        return self.size // self.field_stride

    @property
    def extent_m(self) -> float:
        """Window side in metres (25.6)."""
        return self.size * self.resolution

    @property
    def cell_m(self) -> float:
        """Field cell side in metres (0.4)."""
        return self.field_stride * self.resolution

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RasterSpec:
        return cls(**{k: d[k] for k in ("size", "resolution", "field_stride", "diamond_radius")})


DEFAULT_SPEC = RasterSpec()


@dataclass(frozen=True)
class Window:
    """A raster window placed in the world: its origin corner ``(x0, y0)`` in metres and spec."""

    x0: float
    y0: float
    spec: RasterSpec = DEFAULT_SPEC

    @classmethod
    def centered(cls, center_xy: np.ndarray | tuple[float, float], spec: RasterSpec = DEFAULT_SPEC
                 ) -> Window:
        """Window whose centre is ``center_xy`` (metres)."""
        cx, cy = float(center_xy[0]), float(center_xy[1])
        half = spec.extent_m / 2.0
        return cls(cx - half, cy - half, spec)

    @classmethod
    def covering(cls, points_xy: np.ndarray, spec: RasterSpec = DEFAULT_SPEC) -> Window:
        """Window centred on the bounding box of the finite points ``[..., 2]`` (metres)."""
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            return cls.centered((0.0, 0.0), spec)
        return cls.centered((pts.min(0) + pts.max(0)) / 2.0, spec)

    @property
    def origin(self) -> np.ndarray:
        return np.array([self.x0, self.y0], dtype=np.float64)

    @property
    def center(self) -> np.ndarray:
        return self.origin + self.spec.extent_m / 2.0

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """``[..., 2]`` metres -> ``[..., 2]`` continuous pixel coords ``(u, v)``; NaN passes."""
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim < 2 or xy.shape[-1] != 2:
            return (xy - self.origin) / self.spec.resolution
        o = self.origin
        out = np.empty(xy.shape)  # per axis: a broadcast over an axis of 2 costs ~10x more
        np.subtract(xy[..., 0], o[0], out=out[..., 0])
        np.subtract(xy[..., 1], o[1], out=out[..., 1])
        out /= self.spec.resolution
        return out

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        """``[..., 2]`` pixel coords -> ``[..., 2]`` metres."""
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim < 2 or uv.shape[-1] != 2:
            return uv * self.spec.resolution + self.origin
        o = self.origin
        out = uv * self.spec.resolution
        out[..., 0] += o[0]
        out[..., 1] += o[1]
        return out

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """``[..., 2]`` metres -> ``[..., 2]`` continuous field-cell coords."""
        return self.world_to_pixel(xy) / self.spec.field_stride

    def cell_to_world(self, c: np.ndarray) -> np.ndarray:
        """``[..., 2]`` field-cell coords -> ``[..., 2]`` metres."""
        return self.pixel_to_world(np.asarray(c, dtype=np.float64) * self.spec.field_stride)

    def contains(self, xy: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Boolean ``[...]``: finite points inside the window shrunk by ``margin_m``."""
        uv = self.world_to_pixel(xy) * self.spec.resolution
        lo, hi = margin_m, self.spec.extent_m - margin_m
        with np.errstate(invalid="ignore"):
            inside = (uv >= lo) & (uv < hi)
        return inside[..., 0] & inside[..., 1]

    def to_dict(self) -> dict[str, Any]:
        return {"x0": self.x0, "y0": self.y0, "spec": self.spec.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Window:
        return cls(float(d["x0"]), float(d["y0"]), RasterSpec.from_dict(d["spec"]))


# --- Augmentation: the 8 symmetries of the square (dihedral group D4) ----------------------

def dihedral_pixels(uv: np.ndarray, k: int, flip: bool, size: float) -> np.ndarray:
    """Apply a square symmetry to pixel coords ``[..., 2]`` about the window centre.

    ``flip`` mirrors u (``u -> size - u``) first, then the points are rotated by ``k`` quarter
    turns: one quarter turn maps ``(u, v) -> (v, size - u)``, which is exactly what
    ``np.rot90(array, 1)`` does to an array indexed ``[v, u]`` (see :func:`dihedral_array`).
    Vectors (offsets) transform with :func:`dihedral_vectors`.
    """
    out = np.array(uv, dtype=np.float64, copy=True)
    if flip:
        out[..., 0] = size - out[..., 0]
    for _ in range(k % 4):
        u, v = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0], out[..., 1] = v, size - u
    return out


def dihedral_vectors(d: np.ndarray, k: int, flip: bool) -> np.ndarray:
    """The linear part of :func:`dihedral_pixels` applied to vectors ``[..., 2]``."""
    out = np.array(d, dtype=np.float64, copy=True)
    if flip:
        out[..., 0] = -out[..., 0]
    for _ in range(k % 4):
        a, b = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0], out[..., 1] = b, -a
    return out


def dihedral_array(a: np.ndarray, k: int, flip: bool) -> np.ndarray:
    """Apply the same symmetry to arrays ``[..., rows=v, cols=u]`` (maps, semantics, p channels).

    Vector channels of fields additionally need :func:`dihedral_vectors` on their values.
    """
    out = a[..., ::-1] if flip else a
    return np.ascontiguousarray(np.rot90(out, k % 4, axes=(-2, -1)))
