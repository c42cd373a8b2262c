"""Resampling onto the model grid and covering scenes with windows (app.tiling)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from app.tiling import resample_flat, resample_histories, resample_reference
from ssp.core.geometry import RasterSpec, Window
from ssp.core.tiling import TooManyWindows, plan_windows, window_members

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


def _agent_reference(pos: list, t: list | None, step: float, k: int
                     ) -> tuple[np.ndarray, int, np.ndarray, float]:
    """One agent by hand: the grid (:func:`resample_reference`, ``np.interp``), its finite
    points, the velocity per model step of the last two raw points and the highest speed
    between consecutive raw points (points one step apart without timestamps)."""
    p = np.array(pos, dtype=np.float64)
    times = np.arange(len(p)) * step if t is None else np.array(t, dtype=np.float64)
    grid = resample_reference(p, None if t is None else times, step, k)
    usable = int(np.isfinite(grid).all(-1).sum())
    vel = np.full(2, np.nan)
    vmax = 0.0
    if len(p) >= 2:
        vel = (p[-1] - p[-2]) / (times[-1] - times[-2]) * step
        for i in range(len(p) - 1):
            dt = times[i + 1] - times[i]
            d = math.hypot(*(p[i + 1] - p[i]))
            vmax = max(vmax, d / dt if dt > 0 else math.inf)
    return grid, usable, vel, vmax


def _random_agents(rng: np.random.Generator, n: int, timed: float, min_len: int = 1,
                   max_len: int = 12) -> tuple[list, list]:
    """``n`` agents of ``min_len..max_len`` points (short ones often), a share ``timed`` with
    timestamps: random gaps, or on the 0.4 s grid (a sample exactly on a grid time)."""
    positions, stamps = [], []
    for i in range(n):
        hi = max_len if i % 2 else max(min_len, 3)  # every other agent short
        m = int(rng.integers(min_len, hi + 1))
        positions.append(rng.normal(0, 20, (m, 2)).tolist())
        if rng.random() < timed:
            t0 = float(rng.uniform(-100, 100))
            if i % 3 == 0:
                stamps.append((t0 + 0.4 * np.arange(m)).tolist())
            else:
                stamps.append((t0 + np.cumsum(rng.uniform(0.01, 1.0, m))).tolist())
        else:
            stamps.append(None)
    return positions, stamps


@pytest.mark.parametrize("timed,min_len,step,k", [
    (0.6, 1, 0.4, 8),  # both kinds of agent
    (0.0, 8, 0.4, 8),  # no timestamps, every agent with a full grid: the usual request
    (0.0, 1, 0.4, 8),  # no timestamps, some short
    (1.0, 1, 0.4, 8),  # all with timestamps
    (0.6, 1, 0.1, 4),  # a short grid (0.3 s) of fine steps
])
def test_every_history_field_matches_a_per_agent_reference(timed: float, min_len: int,
                                                           step: float, k: int) -> None:
    rng = np.random.default_rng(int(timed * 10) + min_len + k)
    positions, stamps = _random_agents(rng, 40, timed, min_len)
    if timed == 0.0 and min_len == 1:  # the first agent with exactly two points
        positions[0] = [[1.0, 2.0], [1.5, 1.0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by zero or invalid value is left to warn
        h = resample_histories(positions, stamps, step, k)
    assert h.tracks_m.shape == (40, k, 2) and h.tracks_m.dtype == np.float64
    for i in range(40):
        grid, usable, vel, vmax = _agent_reference(positions[i], stamps[i], step, k)
        np.testing.assert_allclose(h.tracks_m[i], grid, atol=1e-6, err_msg=f"agent {i}")
        assert h.usable[i] == usable, i
        np.testing.assert_allclose(h.raw_velocity[i], vel, rtol=1e-9, err_msg=f"agent {i}")
        np.testing.assert_allclose(h.max_speed_m_s[i], vmax, rtol=1e-9, err_msg=f"agent {i}")


def test_an_empty_request_gives_empty_histories_and_no_window() -> None:
    h = resample_histories([], [], STEP, OBS)
    assert h.tracks_m.shape == (0, OBS, 2) and h.raw_velocity.shape == (0, 2)
    assert h.raw_velocity.dtype == np.float64 and h.max_speed_m_s.dtype == np.float64
    assert h.usable.shape == (0,) and h.usable.dtype == np.int64
    assert h.max_speed_m_s.shape == (0,)
    plan = plan_windows(np.zeros((0, 2)), SPEC, 3.0)
    assert plan.windows == [] and plan.assign.shape == (0,) and plan.assign.dtype == np.int64


def test_resample_flat_takes_float32_points_and_times_and_a_0_1_mask() -> None:
    """What the tensor front end may send: the result is float64 and the same as for the
    float64 values of those float32 numbers."""
    flat = np.array([[0.1, 0.2], [0.4, 0.3], [0.9, 0.1]] + [[0.1 * i, 0.3] for i in range(8)],
                    np.float32)
    times = np.array([0.05, 0.5, 0.9] + [0.0] * 8, np.float32)
    has_t = np.array([1, 0], np.uint8)
    got = resample_flat(flat, [3, 8], has_t, times, STEP, OBS)
    want = resample_flat(flat.astype(np.float64), np.array([3, 8]), np.array([True, False]),
                         times.astype(np.float64), STEP, OBS)
    assert got.tracks_m.dtype == np.float64
    for f in ("tracks_m", "usable", "raw_velocity", "max_speed_m_s"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
    np.testing.assert_array_equal(got.tracks_m[1], flat[3:].astype(np.float64))
    only = resample_flat(flat[3:], [8], np.array([0], np.uint8), times[3:], STEP, OBS)
    assert only.tracks_m.dtype == np.float64


def test_a_grid_time_within_the_tolerance_before_the_first_sample_takes_that_sample() -> None:
    """The grid point 9 us before the first sample (within the 10 us tolerance) is the first
    sample itself, not a line extrapolated back from the next one 0.1 ms later."""
    t = [2.8 - 7 * 0.4 + 9e-6, 2.8 - 7 * 0.4 + 1.1e-4] + [0.4 * k for k in range(2, 8)]
    pos = [[0.0, 0.0], [1.0, 0.0]] + [[1.0 + k, 0.0] for k in range(2, 8)]
    h = resample_histories([pos], [t], STEP, OBS)
    assert h.usable[0] == 8
    np.testing.assert_allclose(h.tracks_m[0, 0], [0.0, 0.0], atol=1e-12)


def test_max_speed_of_two_points_and_of_points_at_the_same_time() -> None:
    h = resample_histories([[[0.0, 0.0], [3.0, 4.0]], [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]],
                           [[1.0, 3.0], [5.0, 5.0, 5.5]], STEP, OBS)
    assert h.max_speed_m_s[0] == 2.5  # 5 m in 2 s
    assert h.max_speed_m_s[1] == math.inf
    one = resample_histories([[[0.0, 0.0], [0.3, 0.4]]], [None], STEP, OBS)
    np.testing.assert_allclose(one.max_speed_m_s, [0.5 / STEP])
    slow = resample_histories([[[0.0, 0.0], [0.1, 0.0]], [[5.0, 5.0], [5.0, 5.2]]],
                              [[0.0, 1.0], [0.0, 1.0]], STEP, OBS)  # 0.1 and 0.2 m/s
    np.testing.assert_allclose(slow.max_speed_m_s, [0.1, 0.2])


def test_one_window_for_one_agent_and_for_a_group_far_from_the_origin() -> None:
    plan = plan_windows(np.array([[7.0, -3.0]]), SPEC, 3.0)
    assert len(plan.windows) == 1 and plan.assign.tolist() == [0]
    assert plan.assign.dtype == np.int64
    np.testing.assert_allclose(plan.windows[0].center, [7.0, -3.0])
    group = np.array([[1000.0, 2000.0], [1010.0, 2012.0], [1004.0, 2019.0]])
    plan = plan_windows(group, SPEC, 3.0)
    assert len(plan.windows) == 1 and plan.assign.tolist() == [0, 0, 0]
    np.testing.assert_allclose(plan.windows[0].center, [1005.0, 2009.5])


def test_the_margin_must_leave_room_in_the_window() -> None:
    with pytest.raises(ValueError, match="leaves no room"):
        plan_windows(np.zeros((2, 2)), SPEC, 12.8)  # 25.6 - 2 * 12.8 = 0
    plan = plan_windows(np.array([[0.0, 0.0], [0.5, 0.5]]), SPEC, 12.4)  # 0.8 m of room
    assert len(plan.windows) == 1


def test_plans_move_with_the_agents() -> None:
    """Translating the agents translates the windows (grid cells are counted from the agents'
    own bounding box, not from the origin)."""
    rng = np.random.default_rng(5)
    pts = rng.uniform([0.0, 0.0], [60.0, 80.0], (300, 2))
    shift = np.array([-4321.5, 1234.25])
    a, b = plan_windows(pts, SPEC, 3.0), plan_windows(pts + shift, SPEC, 3.0)
    assert len(a.windows) == len(b.windows) == 20
    np.testing.assert_array_equal(a.assign, b.assign)
    np.testing.assert_allclose([w.center for w in b.windows],
                               np.array([w.center for w in a.windows]) + shift, atol=1e-9)


@pytest.mark.parametrize("size", [(60.0, 10.0), (100.0, 30.0)])
def test_a_long_street_gets_one_row_of_windows_per_19_6_m(size: tuple[float, float]) -> None:
    """ceil(60 / 19.6) x 1 = 4 windows for a 60 x 10 m street, ceil(100 / 19.6) x
    ceil(30 / 19.6) = 6 x 2 for a 100 x 30 m one; every agent inside its own window's margin."""
    rng = np.random.default_rng(6)
    pts = rng.uniform([0.0, 0.0], size, (2000, 2))
    pts[0], pts[1] = [0.0, 0.0], size  # the corners: the exact box
    plan = plan_windows(pts, SPEC, 3.0)
    want = math.ceil(size[0] / 19.6) * math.ceil(size[1] / 19.6)
    assert len(plan.windows) == want
    for w, win in enumerate(plan.windows):
        assert win.contains(pts[plan.assign == w], margin_m=3.0).all()


def test_agents_on_one_line_are_covered() -> None:
    pts = np.stack([np.linspace(0.0, 50.0, 30), np.full(30, 7.0)], -1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plan = plan_windows(pts, SPEC, 3.0)
    assert len(plan.windows) == 3
    for w, win in enumerate(plan.windows):
        assert win.contains(pts[plan.assign == w], margin_m=3.0).all()


def test_window_limit_is_inclusive_and_reported() -> None:
    pts = np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 0.0]])
    assert len(plan_windows(pts, SPEC, 3.0, max_windows=3).windows) == 3
    with pytest.raises(TooManyWindows) as e:
        plan_windows(pts, SPEC, 3.0, max_windows=2)
    assert e.value.needed == 3 and e.value.limit == 2
    assert str(e.value) == ("agents are spread over an area needing 3 windows of 25.6 m; "
                            "the limit is 2")


def test_windows_carry_the_plans_spec_and_float32_agents_plan_as_float64() -> None:
    spec = RasterSpec(size=128, resolution=0.2)
    pts = np.array([[0.0, 0.0], [60.0, 0.0]])
    assert all(w.spec == spec for w in plan_windows(pts, spec, 3.0).windows)
    assert plan_windows(pts[:1], spec, 3.0).windows[0].spec == spec
    p32 = np.array([[0.1, 0.7], [19.3, 5.1]], np.float32)
    a, b = plan_windows(p32, SPEC, 3.0), plan_windows(p32.astype(np.float64), SPEC, 3.0)
    assert a.windows[0].x0 == b.windows[0].x0 and a.windows[0].y0 == b.windows[0].y0


def test_window_members_when_every_agent_is_assigned() -> None:
    tracks = np.zeros((3, 2, 2))
    got = window_members(Window(0.0, 0.0), tracks, np.ones(3, bool))
    assert got.tolist() == [0, 1, 2] and got.dtype == np.int64


def test_window_members_reach_one_diamond_radius_beyond_each_edge() -> None:
    """A window at (10, 50) draws the 25.6 m square plus 1 m (10 px) on every side, half-open
    like its pixels: [9, 36.6) x [49, 76.6). Neighbours outside in one coordinate only are not
    drawn."""
    win = Window(10.0, 50.0)
    inside = [[9.0, 60.0], [36.5, 60.0], [20.0, 49.0], [20.0, 76.5], [9.0, 49.0]]
    outside = [[8.9, 60.0], [36.6, 60.0], [20.0, 48.9], [20.0, 76.6], [60.0, 60.0],
               [20.0, 20.0], [5.0, 60.0], [20.0, 40.0]]
    pts = np.array([[20.0, 60.0]] + inside + outside)
    tracks = np.repeat(pts[:, None], 2, axis=1)
    tracks[1:, 0] = np.nan  # only the last point
    assigned = np.zeros(len(pts), bool)
    assigned[0] = True
    got = window_members(win, tracks, assigned)
    assert got.tolist() == [0, 1, 2, 3, 4, 5] and got.dtype == np.int64


def test_a_grid_time_exactly_the_tolerance_before_the_first_sample_is_observed() -> None:
    """The oldest grid time (-2.8 s from a last sample at 0 s) exactly 10 us before the first
    sample (``t0 - 1e-5 == -7 * 0.4`` in float64): still observed, here and in the reference."""
    g = -(7 * 0.4)
    t0 = g + 1e-5
    assert t0 - 1e-5 == g
    t = [t0, -2.0, -1.2, -0.4, 0.0]
    pos = [[1.0, 2.0], [2.0, 2.0], [3.0, 2.0], [4.0, 2.0], [5.0, 2.0]]
    h = resample_histories([pos], [t], STEP, OBS)
    assert h.usable[0] == 8
    np.testing.assert_allclose(h.tracks_m[0, 0], [1.0, 2.0], atol=1e-12)
    ref = resample_reference(np.array(pos), np.array(t), STEP, OBS)
    np.testing.assert_allclose(ref[0], [1.0, 2.0], atol=1e-12)
