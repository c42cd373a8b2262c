"""Field encoder and decoder: known values and round trips on synthetic and real windows."""

import warnings

import numpy as np
import pytest

from ssp.data.ethucy import view_window
from ssp.data.windows import windows_for_split
from ssp.models.ssp.decoder import STATUS_LOST, DecoderConfig, accumulate_h, decode, find_peaks
from ssp.models.ssp.fields import (
    ASSOCIATION,
    LOCALIZATION,
    FieldMeta,
    diamond_offsets,
    encode_association,
    encode_localization,
    encode_observation,
    encode_targets,
)


def test_field_metas() -> None:
    assert LOCALIZATION.n_channels == 3 and ASSOCIATION.n_channels == 5
    assert ASSOCIATION.n_vectors == 2
    assert FieldMeta.from_dict(ASSOCIATION.to_dict()) == ASSOCIATION
    assert len(diamond_offsets(2)) == 13


def test_localization_known_values() -> None:
    loc = encode_localization(np.array([[[10.25, 20.75]]]))  # [N=1, T=1, 2] cells
    assert loc.shape == (1, 3, 64, 64)
    # cells whose centre is within Manhattan 2.5 of (10.25, 20.75), counted by brute force
    expected = {(c, r) for c in range(64) for r in range(64)
                if abs(c + 0.5 - 10.25) + abs(r + 0.5 - 20.75) <= 2.5}
    got = {(int(c), int(r)) for r, c in np.argwhere(loc[0, 2] == 1)}
    assert got == expected and len(got) == 15
    # the agent's own cell (10, 20): vector from centre (10.5, 20.5)
    np.testing.assert_allclose(loc[0, :, 20, 10], [-0.25, 0.25, 1.0])
    # two cells right: vector points back left
    np.testing.assert_allclose(loc[0, :, 20, 12], [-2.25, 0.25, 1.0])
    assert loc[0, 2, 20, 13] == 0 and loc[0, 2, 23, 10] == 0


def test_nearest_agent_wins_overlaps() -> None:
    both = encode_localization(np.array([[[10.5, 10.5]], [[12.9, 10.5]]]))
    alone = [encode_localization(np.array([[[10.5, 10.5]]])),
             encode_localization(np.array([[[12.9, 10.5]]]))]
    # cell 11 is nearer agent 0 (1.0 vs 1.4), cell 12 nearer agent 1
    np.testing.assert_allclose(both[0, :, 10, 11], [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(both[0, :, 10, 12], [0.4, 0.0, 1.0], atol=1e-6)
    overlap = int((alone[0][0, 2] * alone[1][0, 2]).sum())
    assert overlap > 0
    assert both[0, 2].sum() == alone[0][0, 2].sum() + alone[1][0, 2].sum() - overlap


def test_association_anchored_at_previous_position() -> None:
    prev = np.array([[[5.5, 5.5]]])
    cur = np.array([[[6.5, 5.0]]])
    a = encode_association(prev, cur)
    assert a[0, 4].sum() == 13  # anchored at a cell centre: the 13-cell diamond
    np.testing.assert_allclose(a[0, :, 5, 5], [0.0, 0.0, 1.0, -0.5, 1.0])
    # absent at t -> no association cells
    a2 = encode_association(prev, np.full((1, 1, 2), np.nan))
    assert a2.sum() == 0


def _straight_tracks(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    start = rng.uniform(60, 196, (n, 2))
    vel = rng.normal(0, 3, (n, 2))
    return start[:, None] + vel[:, None] * np.arange(-7, 13)[None, :, None]  # [N, 20, 2] px


@pytest.mark.parametrize("mode", ["field", "ed"])
def test_round_trip_synthetic(mode: str) -> None:
    """Encoding a known future and decoding it recovers it (the representation's ceiling)."""
    cand = _straight_tracks(200, 0)
    cand = cand[((cand > 2) & (cand < 254)).all((1, 2))]
    # greedily keep agents at least 12 px from every kept one at every step
    kept: list[np.ndarray] = []
    for tr in cand:
        if all(np.linalg.norm(tr - k, axis=-1).min() > 12 for k in kept):
            kept.append(tr)
    px = np.stack(kept)
    assert len(px) >= 5
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    res = decode(loc, assoc, px[:, 7], px[:, 6], cfg=DecoderConfig(mode=mode))
    assert (res.status == 0).all()
    err = np.linalg.norm(res.positions_px - px[:, 8:], axis=-1)
    tol = 0.06 if mode == "field" else 1e-4  # ED takes one exact vote; H peaks are fitted (<6 mm)
    assert err.max() < tol


def test_lost_agent_is_reported_and_continued() -> None:
    px = _straight_tracks(2, 3)
    px[1] = px[0] + 60.0
    fut = px[:, 8:].copy()
    fut[1, 5:] = np.nan  # agent 1 leaves the data at step 5
    loc, assoc = encode_targets(px[:, 7] / 4, fut / 4)
    res = decode(loc, assoc, px[:, 7], px[:, 6])
    assert res.status[0] == 0 and res.status[1] == STATUS_LOST
    assert res.lost_step[1] == 5
    assert np.isfinite(res.positions_px).all()
    # continued at constant velocity from the last chained step
    v = res.positions_px[1, 4] - res.positions_px[1, 3]
    np.testing.assert_allclose(res.positions_px[1, 7] - res.positions_px[1, 6], v, atol=1e-9)


def test_h_map_mass_and_peak() -> None:
    votes = np.array([[100.3, 40.8]] * 5)
    h = accumulate_h(votes, np.ones(5), 256, 1.0)
    assert h.sum() == pytest.approx(5.0, rel=1e-4)
    peaks = find_peaks(h, 0.1, 2)
    np.testing.assert_array_equal(peaks, [[100, 40]])


def test_round_trip_real_windows() -> None:
    """Oracle fields of real hotel windows decode to the ground truth (ADE well under 3 cm)."""
    windows = windows_for_split("hotel", "test", protocol=True)[::25]
    errs = []
    for w in windows:
        win = view_window(w.view)
        px = win.world_to_pixel(w.tracks)
        loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
        ev = w.eval_mask
        res = decode(loc, assoc, px[ev, 7], px[ev, 6])
        pred = win.pixel_to_world(res.positions_px)
        errs.append(np.linalg.norm(pred - w.tracks[ev, 8:], axis=-1).mean(1))
    e = np.concatenate(errs)
    assert len(e) > 20
    assert e.mean() < 0.03


# -- the encoders against a brute-force reference ---------------------------------------------

def _owners(pos: np.ndarray, radius: int, grid: int) -> np.ndarray:
    """Brute force, per cell: the agent whose exact position is within Manhattan
    ``radius + 0.5`` of the cell centre, the nearest (Euclidean) winning, ties to the lower
    index; -1 where none. ``pos``: ``[N, 2]`` cell coords of one step (NaN = absent)."""
    own = np.full((grid, grid), -1)
    for r in range(grid):
        for c in range(grid):
            best = None
            for a, (x, y) in enumerate(pos):
                if not (np.isfinite(x) and np.isfinite(y)):
                    continue
                dx, dy = (c + 0.5) - x, (r + 0.5) - y
                if abs(dx) + abs(dy) <= radius + 0.5 and (best is None
                                                          or dx * dx + dy * dy < best[0]):
                    best = (dx * dx + dy * dy, a)
            if best is not None:
                own[r, c] = best[1]
    return own


def _vectors(own: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the vector from the cell centre to its owner's position (0 where none)."""
    grid = own.shape[0]
    cc, rr = np.meshgrid(np.arange(grid) + 0.5, np.arange(grid) + 0.5)
    p = pos[np.maximum(own, 0)]
    return (np.where(own >= 0, p[..., 0] - cc, 0.0), np.where(own >= 0, p[..., 1] - rr, 0.0))


def _scene(seed: int, n: int, t_steps: int, grid: int) -> np.ndarray:
    """``[N, T, 2]`` cell coords: random ones (some off the grid, some on cell edges and
    centres), a pair placed symmetrically about a cell centre (a tie), some absent."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-3, grid + 3, (n, t_steps, 2))
    pos[::3] = np.round(pos[::3] * 2) / 2  # on cell edges and centres
    pos[0, :] = [5.5 - 1.0, 5.5]  # agents 0 and 1 one cell either side of the centre of (5, 5)
    pos[1, :] = [5.5 + 1.0, 5.5]
    pos[rng.random((n, t_steps)) < 0.15] = np.nan
    pos[2, 0, 0] = np.nan  # one coordinate only
    return pos


@pytest.mark.parametrize("radius,grid", [(2, 16), (1, 12), (3, 20)])
def test_localization_matches_the_brute_force_rule(radius: int, grid: int) -> None:
    pos = _scene(radius, 9, 3, grid)
    meta = FieldMeta("loc", ("p", "dy", "dx"), radius=radius)  # channels in another order
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # NaN (absent) positions raise no warning
        loc = encode_localization(pos, grid, meta)
    assert loc.shape == (3, 3, grid, grid) and loc.dtype == np.float32
    for t in range(3):
        own = _owners(pos[:, t], radius, grid)
        dx, dy = _vectors(own, pos[:, t])
        np.testing.assert_array_equal(loc[t, 0], own >= 0)
        np.testing.assert_allclose(loc[t, 2], dx, atol=1e-6)
        np.testing.assert_allclose(loc[t, 1], dy, atol=1e-6)
    assert loc[0, 0, 5, 5] == 1 and loc[0, 2, 5, 5] == -1.0  # the tie: the lower index wins


def test_observation_field_matches_the_brute_force_rule() -> None:
    pos = _scene(7, 8, 1, 16)[:, 0]
    vel = np.random.default_rng(8).normal(0, 1, (8, 2))
    own = _owners(pos, 2, 16)
    k = own.max()  # an agent that owns cells
    vel[k] = np.nan  # its velocity unknown: 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs = encode_observation(pos, vel, 16)
    assert obs.shape == (5, 16, 16) and obs.dtype == np.float32
    dx, dy = _vectors(own, pos)
    v = np.nan_to_num(vel)[np.maximum(own, 0)]
    np.testing.assert_allclose(obs[0], dx, atol=1e-6)
    np.testing.assert_allclose(obs[1], dy, atol=1e-6)
    np.testing.assert_array_equal(obs[2], own >= 0)
    np.testing.assert_allclose(obs[3], np.where(own >= 0, v[..., 0], 0), atol=1e-6)
    np.testing.assert_allclose(obs[4], np.where(own >= 0, v[..., 1], 0), atol=1e-6)
    assert k >= 0 and (obs[3:, own == k] == 0).all()
    # channel order from the meta, velocity last
    meta = FieldMeta("loc", ("p", "dx", "dy"), radius=1)
    obs = encode_observation(pos, vel, 16, meta)
    own = _owners(pos, 1, 16)
    dx, _ = _vectors(own, pos)
    np.testing.assert_array_equal(obs[0], own >= 0)
    np.testing.assert_allclose(obs[1], dx, atol=1e-6)
    np.testing.assert_allclose(obs[3], np.where(own >= 0, v[..., 0], 0), atol=1e-6)


def test_observation_field_known_values_on_the_default_grid() -> None:
    obs = encode_observation(np.array([[10.25, 20.75]]), np.array([[0.5, -1.5]]))
    assert obs.shape == (5, 64, 64) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:, 20, 10], [-0.25, 0.25, 1.0, 0.5, -1.5])
    np.testing.assert_allclose(obs[:, 20, 12], [-2.25, 0.25, 1.0, 0.5, -1.5])
    np.testing.assert_allclose(obs[:, 21, 11], [-1.25, -0.75, 1.0, 0.5, -1.5])
    assert obs[2].sum() == 15 and obs[:, 20, 13].sum() == 0


def test_association_matches_the_brute_force_rule() -> None:
    prev = _scene(11, 8, 3, 16)
    cur = prev + np.random.default_rng(12).normal(0, 1, prev.shape)
    cur[4, 1] = np.nan  # absent at t: no cells at t although present at t-1
    meta = FieldMeta("a", ("p", "dx", "dy", "dx_prev", "dy_prev"), radius=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = encode_association(prev, cur, 16, meta)
    assert a.shape == (3, 5, 16, 16) and a.dtype == np.float32
    for t in range(3):
        anchor = prev[:, t].copy()
        anchor[~(np.isfinite(prev[:, t]).all(-1) & np.isfinite(cur[:, t]).all(-1))] = np.nan
        own = _owners(anchor, 2, 16)
        dxp, dyp = _vectors(own, anchor)
        dx, dy = _vectors(own, cur[:, t])
        np.testing.assert_array_equal(a[t, 0], own >= 0)
        np.testing.assert_allclose(a[t, 3], dxp, atol=1e-6)
        np.testing.assert_allclose(a[t, 4], dyp, atol=1e-6)
        np.testing.assert_allclose(a[t, 1], dx, atol=1e-5)
        np.testing.assert_allclose(a[t, 2], dy, atol=1e-5)


def test_encoders_take_integer_coordinates_and_default_to_the_64_grid() -> None:
    a = encode_association([[[5, 5]]], [[[6, 5]]])
    assert a.shape == (1, 5, 64, 64) and a.dtype == np.float32
    np.testing.assert_allclose(a[0, :, 5, 5], [-0.5, -0.5, 0.5, -0.5, 1.0])
    loc = encode_localization([[[5, 5]]])
    np.testing.assert_allclose(loc[0, :, 5, 5], [-0.5, -0.5, 1.0])
    assert loc.shape == (1, 3, 64, 64) and loc[0, 2].sum() == 12  # a corner: 12 cells


def test_encoders_without_agents_answer_empty_fields() -> None:
    for grid in (64, 8):
        assert (encode_localization(np.zeros((0, 3, 2)), grid) == 0).all()
        assert encode_localization(np.zeros((0, 3, 2)), grid).shape == (3, 3, grid, grid)
        obs = encode_observation(np.zeros((0, 2)), np.zeros((0, 2)), grid)
        assert obs.shape == (5, grid, grid) and obs.dtype == np.float32 and not obs.any()
        a = encode_association(np.zeros((0, 4, 2)), np.zeros((0, 4, 2)), grid)
        assert a.shape == (4, 5, grid, grid) and a.dtype == np.float32 and not a.any()
    assert encode_localization(np.zeros((0, 3, 2))).dtype == np.float32


def test_encode_targets_uses_the_given_metas() -> None:
    loc_meta = FieldMeta("loc", ("p", "dx", "dy"), radius=1)
    assoc_meta = FieldMeta("a", ("p", "dx", "dy", "dx_prev", "dy_prev"), radius=1)
    last = np.array([[5.5, 5.5]])
    fut = np.array([[[6.5, 5.5], [7.5, 6.0]]])
    loc, a = encode_targets(last, fut, 16, loc_meta, assoc_meta)
    np.testing.assert_array_equal(loc, encode_localization(fut, 16, loc_meta))
    np.testing.assert_array_equal(a, encode_association(
        np.array([[[5.5, 5.5], [6.5, 5.5]]]), fut, 16, assoc_meta))
    assert loc[0, 0].sum() == 5 and a[0, 0].sum() == 5  # radius 1: 5-cell diamonds
    np.testing.assert_allclose(a[1, :, 5, 6], [1.0, 1.0, 0.5, 0.0, 0.0])


def test_field_meta_dict_and_channel_errors() -> None:
    assert LOCALIZATION.to_dict() == {"name": "localization", "channels": ["dx", "dy", "p"],
                                      "stride": 4, "radius": 2}
    m = FieldMeta("x", ("dx", "dy", "p"), stride=8, radius=3)
    assert FieldMeta.from_dict(m.to_dict()) == m
    with pytest.raises(ValueError, match=r"^field 'localization' has no channel 'vx' "
                                         r"\(channels \['dx', 'dy', 'p'\]\)$"):
        LOCALIZATION.index("vx")
