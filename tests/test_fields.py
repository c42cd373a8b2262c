"""Field encoder and decoder: known values and round trips on synthetic and real windows."""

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
