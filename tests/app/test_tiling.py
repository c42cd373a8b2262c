"""Resampling onto the model grid and covering scenes with windows (app.tiling)."""

from __future__ import annotations

import numpy as np
import pytest

from app.tiling import (
    TooManyWindows,
    plan_windows,
    resample_histories,
    resample_reference,
    window_members,
)
from ssp.core.geometry import RasterSpec, Window

SPEC = RasterSpec()
STEP, OBS = 0.4, 8


def test_timestamps_on_a_finer_grid_known_values() -> None:
    # 5 Hz samples of x = 2 t, y = t^2: the 0.4 s grid ending at t = 3.0 lands on samples.
    t = np.round(np.arange(0, 3.0001, 0.2), 6)
    pos = np.stack([2 * t, t ** 2], -1)
    h = resample_histories([pos.tolist()], [t.tolist()], STEP, OBS)
    grid = 3.0 - STEP * np.arange(OBS - 1, -1, -1)
    np.testing.assert_allclose(h.tracks_m[0, :, 0], 2 * grid, atol=1e-9)
    np.testing.assert_allclose(h.tracks_m[0, :, 1], grid ** 2, atol=1e-9)
    assert h.usable[0] == OBS


def test_timestamps_interpolate_between_samples_and_across_gaps() -> None:
    # Samples at 0, 1.0, 1.1, 2.3 s (a gap of 1.2 s); linear in between.
    t = [0.0, 1.0, 1.1, 2.3]
    pos = [[0.0, 0.0], [1.0, 10.0], [2.0, 10.0], [2.0, 22.0]]
    h = resample_histories([pos], [t], STEP, OBS)
    # Grid: 2.3 - 0.4 k -> 2.3, 1.9, 1.5, 1.1, 0.7, 0.3, then -0.1, -0.5 before the first sample.
    want = np.full((OBS, 2), np.nan)
    want[-1] = [2.0, 22.0]
    want[-2] = [2.0, 10.0 + 12.0 * (1.9 - 1.1) / 1.2]
    want[-3] = [2.0, 10.0 + 12.0 * (1.5 - 1.1) / 1.2]
    want[-4] = [2.0, 10.0]
    want[-5] = [0.7, 7.0]
    want[-6] = [0.3, 3.0]
    np.testing.assert_allclose(h.tracks_m[0], want, atol=1e-9)
    assert h.usable[0] == 6


def test_points_older_than_the_grid_only_anchor_its_first_point() -> None:
    # 20 s of history at 1 Hz; only the last 2.8 s (+ the sample before) matter.
    t = np.arange(0.0, 21.0)
    pos = np.stack([t * 0.5, np.zeros_like(t)], -1)
    h = resample_histories([pos.tolist()], [t.tolist()], STEP, OBS)
    np.testing.assert_allclose(h.tracks_m[0, :, 0], 0.5 * (20.0 - STEP * np.arange(7, -1, -1)))
    assert h.usable[0] == OBS


def test_without_timestamps_the_newest_points_are_used() -> None:
    long = [[float(i), 0.0] for i in range(12)]
    short = [[5.0, 5.0], [6.0, 5.0], [7.0, 5.0]]
    h = resample_histories([long, short, [[1.0, 2.0]]], [None, None, None], STEP, OBS)
    np.testing.assert_array_equal(h.tracks_m[0, :, 0], np.arange(4, 12))
    assert np.isnan(h.tracks_m[1, :5]).all()
    np.testing.assert_array_equal(h.tracks_m[1, 5:, 0], [5, 6, 7])
    np.testing.assert_array_equal(h.usable, [8, 3, 1])
    np.testing.assert_allclose(h.raw_velocity[1], [1.0, 0.0])
    assert np.isnan(h.raw_velocity[2]).all()


def test_vectorised_resampling_matches_the_per_agent_reference() -> None:
    rng = np.random.default_rng(7)
    positions, stamps = [], []
    for i in range(60):
        n = int(rng.integers(1, 40))
        t = np.cumsum(rng.uniform(0.01, 1.0, n)) + rng.uniform(-1e6, 1e6)
        positions.append(rng.normal(0, 20, (n, 2)).tolist())
        stamps.append(t.tolist() if i % 3 else None)
    h = resample_histories(positions, stamps, STEP, OBS)
    for i in range(60):
        ref = resample_reference(np.array(positions[i]),
                                 None if stamps[i] is None else np.array(stamps[i]), STEP, OBS)
        np.testing.assert_allclose(h.tracks_m[i], ref, atol=1e-6, err_msg=f"agent {i}")
        assert np.isfinite(h.tracks_m[i, -1]).all()


def test_sub_step_history_keeps_its_raw_velocity_per_model_step() -> None:
    h = resample_histories([[[0.0, 0.0], [0.1, 0.0]]], [[10.0, 10.1]], STEP, OBS)
    assert h.usable[0] == 1
    np.testing.assert_allclose(h.raw_velocity[0], [0.4, 0.0])  # 1 m/s = 0.4 m per step


def test_agents_within_one_window_get_one_centred_window() -> None:
    pts = np.array([[0.0, 0.0], [19.0, 5.0], [3.0, 19.5]])
    plan = plan_windows(pts, SPEC, margin_m=3.0)
    assert len(plan.windows) == 1
    np.testing.assert_allclose(plan.windows[0].center, [9.5, 9.75])
    assert plan.windows[0].contains(pts, margin_m=3.0).all()


def test_a_60_by_80_m_plaza_is_covered_by_several_windows() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.0, 0.0], [60.0, 80.0], (700, 2))
    plan = plan_windows(pts, SPEC, margin_m=3.0)
    # ceil(60 / 19.6) x ceil(80 / 19.6) = 4 x 5 cells, all occupied at this density.
    assert len(plan.windows) == 20
    assert plan.assign.shape == (700,)
    for w, win in enumerate(plan.windows):
        mine = pts[plan.assign == w]
        assert len(mine) > 0
        assert win.contains(mine, margin_m=3.0).all()
        # "most central": no other window has the agent closer to its centre (Chebyshev).
    centres = np.array([w.center for w in plan.windows])
    cheb = np.abs(pts[:, None] - centres[None]).max(-1)
    np.testing.assert_allclose(cheb[np.arange(700), plan.assign], cheb.min(1))


def test_window_count_grows_with_area_not_with_agents() -> None:
    rng = np.random.default_rng(4)
    few = plan_windows(rng.uniform(0, 18, (5, 2)), SPEC, 3.0)
    many = plan_windows(rng.uniform(0, 18, (2000, 2)), SPEC, 3.0)
    assert len(few.windows) == len(many.windows) == 1
    two_groups = np.concatenate([rng.uniform(0, 5, (50, 2)), rng.uniform(500, 505, (50, 2))])
    assert len(plan_windows(two_groups, SPEC, 3.0).windows) == 2  # empty cells are dropped


def test_too_many_windows_raises() -> None:
    pts = np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 0.0]])
    with pytest.raises(TooManyWindows) as e:
        plan_windows(pts, SPEC, 3.0, max_windows=2)
    assert e.value.needed == 3


def test_window_members_puts_assigned_agents_first_and_adds_touching_neighbours() -> None:
    win = Window(0.0, 0.0)
    tracks = np.full((4, 2, 2), np.nan)
    tracks[:, -1] = [[30.0, 5.0], [5.0, 5.0], [26.0, 5.0], [100.0, 100.0]]
    tracks[0, 0] = [20.0, 5.0]  # was inside earlier
    assigned = np.array([False, True, False, False])
    # Agent 2 is 0.4 m outside the window but within a diamond radius (1 m): drawn partly.
    np.testing.assert_array_equal(window_members(win, tracks, assigned), [1, 0, 2])


# Literal known values (not derived from app.tiling's own constants): 8 samples at 2.5 Hz span
# exactly the 2.8 s of the 8-point grid, so every sample is a grid point and all 8 are usable.
# In floating point 2.8 - 0.0 and 7 * 0.4 differ in the last bit: a grid time a hair before the
# first timestamp must still count as observed.
@pytest.mark.parametrize("stamps", [
    [0.0, 0.4, 0.8, 1.2, 1.6, 2.0, 2.4, 2.8],
    [0.8, 1.2, 1.6, 2.0, 2.4, 2.8, 3.2, 3.6],
    [1.2, 1.6, 2.0, 2.4, 2.8, 3.2, 3.6, 4.0],
])
def test_8_samples_at_2p5_hz_give_8_usable_points(stamps: list[float]) -> None:
    pos = [[1.0 * k, -0.5 * k] for k in range(8)]
    h = resample_histories([pos], [stamps], STEP, OBS)
    assert h.usable[0] == 8
    np.testing.assert_allclose(h.tracks_m[0], pos, atol=1e-9)


def test_eth_style_2p5_hz_windows_keep_their_oldest_point() -> None:
    """2000 windows as an ETH/UCY client sends them: frame numbers 10 apart per 0.4 s,
    timestamps frame * 0.04 s rounded to the millisecond; each window of 8 frames has 8 usable
    points, the oldest one exactly the first sample."""
    rng = np.random.default_rng(0)
    f0 = rng.integers(0, 20000, 2000)
    stamps = [[round(float(f + 10 * k) * 0.04, 3) for k in range(8)] for f in f0]
    pos = [[[0.3 * k, 0.1 * k] for k in range(8)] for _ in f0]
    h = resample_histories(pos, stamps, STEP, OBS)
    np.testing.assert_array_equal(h.usable, np.full(2000, 8))
    np.testing.assert_allclose(h.tracks_m[:, 0], np.zeros((2000, 2)), atol=1e-9)


def test_a_grid_point_clearly_before_the_first_sample_is_missing() -> None:
    """The other side of the tolerance: 1 ms before the first timestamp is not observed."""
    h = resample_histories([[[0.0, 0.0], [1.0, 0.0]]], [[10.001, 12.8]], STEP, OBS)
    assert h.usable[0] == 7
    assert np.isnan(h.tracks_m[0, 0]).all()
