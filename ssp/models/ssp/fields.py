"""Composite fields: descriptions shared by the target encoder, the network head and the decoder.

Two field types (paper III.B), both on the 64x64 cell grid (stride 4 px = 0.4 m):

* Localization ``L_t`` (3 ch: ``dx, dy, p``): every cell whose centre is within Manhattan
  distance ``d0 + 0.5`` cells of an agent's exact position at step t holds the vector from the
  cell centre to that position.
* Association ``A_t`` (5 ch: ``dx_prev, dy_prev, dx, dy, p``): every cell within
  ``d0 + 0.5`` cells of the agent's position at step ``t-1`` holds the vectors from the cell
  centre to the agent's position at ``t-1`` and at ``t``. It is anchored at ``t-1`` because
  that is the position the decoder already knows when it links step t. At the first future
  step ``t-1`` is the last observation.

Choices (documented in the README):

* Offsets are in **cell units** (1 = 4 px = 0.4 m). With ``d0 = 2`` the localization offsets lie
  within about +-2.5 and association offsets within about +-(2.5 + one step of motion): well
  scaled for an MSE loss without normalisation.
* ``d0 = 2`` cells (a 12-13 cell diamond, about 1 m Manhattan): enough votes per agent for the
  ensemble (Eq. 1) while keeping neighbours 1 m apart mostly apart; when diamonds overlap the
  nearest agent (Euclidean distance from the cell centre) wins, as in the paper.
* Ground-truth confidence ``p = 1`` inside the diamond, 0 elsewhere (paper IV.B).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FieldMeta:
    """One field type: its channel names, stride (px per cell) and Manhattan radius d0 (cells)."""

    name: str
    channels: tuple[str, ...]
    stride: int = 4
    radius: int = 2

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def n_vectors(self) -> int:
        """Number of (dx, dy) vector pairs before the final confidence channel."""
        return (self.n_channels - 1) // 2

    def index(self, channel: str) -> int:
        """The position of ``channel`` (e.g. ``"dx"``) in the field's channel axis."""
        try:
            return self.channels.index(channel)
        except ValueError:
            raise ValueError(f"field {self.name!r} has no channel {channel!r} "
                             f"(channels {list(self.channels)})") from None

    @property
    def confidence(self) -> int:
        """The position of the confidence channel ``p``."""
        return self.index("p")

    @property
    def claim_radius(self) -> float:
        """Manhattan distance (cells) from an agent within which a cell centre belongs to it:
        ``d0 + 0.5``."""
        return self.radius + 0.5

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FieldMeta:
        return cls(d["name"], tuple(d["channels"]), int(d["stride"]), int(d["radius"]))


LOCALIZATION = FieldMeta("localization", ("dx", "dy", "p"))
ASSOCIATION = FieldMeta("association", ("dx_prev", "dy_prev", "dx", "dy", "p"))


def diamond_offsets(radius: int) -> np.ndarray:
    """``[K, 2]`` integer offsets ``(dc, dr)`` with ``|dc| + |dr| <= radius``."""
    r = np.arange(-radius, radius + 1)
    dc, dr = np.meshgrid(r, r, indexing="xy")
    keep = np.abs(dc) + np.abs(dr) <= radius
    return np.stack([dc[keep], dr[keep]], axis=-1)


def _claim_cells(anchors: np.ndarray, radius: int, grid: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assign cells to the nearest anchor.

    A cell belongs to an anchor when the Manhattan distance from the cell centre to the exact
    anchor position is at most ``radius + 0.5`` (12 or 13 cells for radius 2). Measuring from the
    exact position (not from its cell index) makes the rule commute exactly with the square's
    symmetries, also for positions on cell boundaries (common in data stored with 1-2 decimals).

    Args:
        anchors: ``[S, N, 2]`` continuous cell coords per slice s (NaN = absent).
        radius: d0 in cells.
        grid: cells per side.

    Returns:
        ``(s, flat_cell, agent)`` index arrays, one entry per claimed cell (unique per s, cell).
    """
    s_steps, n, _ = anchors.shape
    offs = diamond_offsets(radius + 1)  # [K, 2] candidates around floor(anchor)
    with np.errstate(invalid="ignore"):
        base = np.floor(anchors).astype(np.int64)  # [S, N, 2]
    # x and y as separate [S, N, K] arrays (reductions over a length-2 axis are slow)
    cx = base[:, :, 0:1] + offs[:, 0]
    cy = base[:, :, 1:2] + offs[:, 1]
    dx = (cx + 0.5) - anchors[:, :, 0:1]
    dy = (cy + 0.5) - anchors[:, :, 1:2]
    with np.errstate(invalid="ignore"):
        inb = ((cx >= 0) & (cx < grid) & (cy >= 0) & (cy < grid)
               & (np.abs(dx) + np.abs(dy) <= radius + 0.5))
    s_idx = np.broadcast_to(np.arange(s_steps)[:, None, None], inb.shape)[inb]
    a_idx = np.broadcast_to(np.arange(n)[None, :, None], inb.shape)[inb]
    flat = cy[inb] * grid + cx[inb]
    dxi, dyi = dx[inb], dy[inb]
    d = dxi * dxi + dyi * dyi
    key = s_idx * grid * grid + flat
    order = np.lexsort((d, key))  # by key, then by distance: first of each key is nearest
    key_sorted = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = key_sorted[1:] != key_sorted[:-1]
    win = order[first]
    return s_idx[win], flat[win], a_idx[win]


def encode_localization(pos_cells: np.ndarray, grid: int = 64, meta: FieldMeta = LOCALIZATION
                        ) -> np.ndarray:
    """Localization targets.

    Args:
        pos_cells: ``[N, T, 2]`` agent positions in continuous cell coords (NaN = absent).
        grid: cells per side (64).

    Returns:
        ``[T, C, grid, grid]`` float32 in ``meta``'s channel order (``C = meta.n_channels``, 3
        by default): ``(dx, dy)`` from cell centre to the agent (cells), ``p``.
    """
    pos = np.asarray(pos_cells, dtype=np.float64).transpose(1, 0, 2)  # [T, N, 2]
    t_steps, n_ch = pos.shape[0], meta.n_channels
    out = np.zeros((t_steps, n_ch, grid * grid), dtype=np.float32)
    if pos.shape[1] == 0:
        return out.reshape(t_steps, n_ch, grid, grid)
    s, flat, a = _claim_cells(pos, meta.radius, grid)
    cx = flat % grid + 0.5
    cy = flat // grid + 0.5
    out[s, meta.index("dx"), flat] = pos[s, a, 0] - cx
    out[s, meta.index("dy"), flat] = pos[s, a, 1] - cy
    out[s, meta.confidence, flat] = 1.0
    return out.reshape(t_steps, n_ch, grid, grid)


def encode_observation(last_cells: np.ndarray, vel_cells: np.ndarray, grid: int = 64,
                       meta: FieldMeta = LOCALIZATION) -> np.ndarray:
    """The network's ``l_obs`` input: the localization field of the last observation plus the
    owning agent's velocity in the same cells.

    Args:
        last_cells: ``[N, 2]`` last observed positions (cell coords, NaN = absent).
        vel_cells: ``[N, 2]`` displacement per step (cells per step; 0 if unknown).

    Returns:
        ``[C + 2, grid, grid]`` float32: the localization channels in ``meta``'s order
        (``dx, dy, p`` by default), then ``vx, vy``.
    """
    pos = np.asarray(last_cells, dtype=np.float64)[None]  # [1, N, 2]
    n_ch = meta.n_channels + 2
    out = np.zeros((n_ch, grid * grid), dtype=np.float32)
    if pos.shape[1] == 0:
        return out.reshape(n_ch, grid, grid)
    vel = np.nan_to_num(np.asarray(vel_cells, dtype=np.float64))
    _, flat, a = _claim_cells(pos, meta.radius, grid)
    out[meta.index("dx"), flat] = pos[0, a, 0] - (flat % grid + 0.5)
    out[meta.index("dy"), flat] = pos[0, a, 1] - (flat // grid + 0.5)
    out[meta.confidence, flat] = 1.0
    out[n_ch - 2, flat] = vel[a, 0]
    out[n_ch - 1, flat] = vel[a, 1]
    return out.reshape(n_ch, grid, grid)


def encode_association(prev_cells: np.ndarray, cur_cells: np.ndarray, grid: int = 64,
                       meta: FieldMeta = ASSOCIATION) -> np.ndarray:
    """Association targets, anchored at the previous position.

    Args:
        prev_cells: ``[N, T, 2]`` positions at step t-1 (cell coords, NaN = absent).
        cur_cells: ``[N, T, 2]`` positions at step t. An agent contributes at step t only if
            it is present at both t-1 and t.

    Returns:
        ``[T, C, grid, grid]`` float32 in ``meta``'s channel order (``C = meta.n_channels``,
        by default 5: ``(dx_prev, dy_prev, dx, dy, p)``).
    """
    prev = np.asarray(prev_cells, dtype=np.float64).transpose(1, 0, 2).copy()  # [T, N, 2]
    cur = np.asarray(cur_cells, dtype=np.float64).transpose(1, 0, 2)
    both = np.isfinite(prev).all(-1) & np.isfinite(cur).all(-1)
    prev[~both] = np.nan
    t_steps, n_ch = prev.shape[0], meta.n_channels
    out = np.zeros((t_steps, n_ch, grid * grid), dtype=np.float32)
    if prev.shape[1] == 0:
        return out.reshape(t_steps, n_ch, grid, grid)
    s, flat, a = _claim_cells(prev, meta.radius, grid)
    cx = flat % grid + 0.5
    cy = flat // grid + 0.5
    out[s, meta.index("dx_prev"), flat] = prev[s, a, 0] - cx
    out[s, meta.index("dy_prev"), flat] = prev[s, a, 1] - cy
    out[s, meta.index("dx"), flat] = cur[s, a, 0] - cx
    out[s, meta.index("dy"), flat] = cur[s, a, 1] - cy
    out[s, meta.confidence, flat] = 1.0
    return out.reshape(t_steps, n_ch, grid, grid)


def encode_targets(obs_last_cells: np.ndarray, fut_cells: np.ndarray, grid: int = 64,
                   loc_meta: FieldMeta = LOCALIZATION, assoc_meta: FieldMeta = ASSOCIATION
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Both target fields for one window.

    Args:
        obs_last_cells: ``[N, 2]`` last observed position per agent (cell coords, NaN = absent).
        fut_cells: ``[N, T_pred, 2]`` future positions (cell coords, NaN = absent).

    Returns:
        ``(L [T_pred, 3, g, g], A [T_pred, 5, g, g])`` float32 (channels as the metas say).
    """
    fut = np.asarray(fut_cells, dtype=np.float64)
    prev = np.concatenate([np.asarray(obs_last_cells, np.float64)[:, None], fut[:, :-1]], axis=1)
    return (encode_localization(fut, grid, loc_meta),
            encode_association(prev, fut, grid, assoc_meta))


def dihedral_field(field: np.ndarray, k: int, flip: bool, meta: FieldMeta) -> np.ndarray:
    """Apply a square symmetry to a field array ``[..., C, g, g]`` (values and positions)."""
    from ssp.core.geometry import dihedral_array, dihedral_vectors

    out = dihedral_array(field, k, flip).copy()
    for v in range(meta.n_vectors):
        vec = np.stack([out[..., 2 * v, :, :], out[..., 2 * v + 1, :, :]], axis=-1)
        vec = dihedral_vectors(vec, k, flip)
        out[..., 2 * v, :, :] = vec[..., 0]
        out[..., 2 * v + 1, :, :] = vec[..., 1]
    return out
