"""Issue 13's faster request path against the code it replaced (``before_issue13.py``), bit for
bit on random inputs: resampling and speeds (app/tiling.py), window members, the bound on the
answers (app/limits.py), the merge with its fallbacks (app/pipeline.py), the binary path's
histories (app/oip_tracks.py), the occupancy scatter, the window's pixel transforms and the
calibration's scales. Random agents mix what the fast paths leave out: timestamps, gaps, single
points, several windows, neighbours, non-finite outputs, lost chains, points on the bound."""

from __future__ import annotations

from typing import Any

import before_issue13 as before
import numpy as np
import pytest

from app import limits, oip_tracks, pipeline, tiling
from app.tiling import Histories
from ssp.contracts.predictor import StagedPredictor, WindowOutput
from ssp.core import calibration
from ssp.core import tiling as core_tiling
from ssp.core.geometry import RasterSpec, Window
from ssp.models.ssp.raster import rasterize

SEEDS = range(12)


def _same(a: Any, b: Any) -> None:
    """Equal dtype, shape and bytes (NaN where NaN, the sign of zero)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def _same_histories(a: Histories, b: Histories) -> None:
    for f in ("tracks_m", "usable", "raw_velocity", "max_speed_m_s"):
        _same(getattr(a, f), getattr(b, f))


def _agents(rng: np.random.Generator, n: int, timed: float, max_len: int = 12
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(flat, lengths, has_t, times)`` of ``n`` random agents, a share ``timed`` of them with
    timestamps (irregular steps, gaps, the odd repeated time), some of a single point."""
    lengths = rng.integers(1, max_len + 1, n)
    lengths[rng.random(n) < 0.1] = 1
    flat = np.cumsum(rng.normal(0, 0.4, (int(lengths.sum()), 2)), 0) + rng.normal(0, 5, 2)
    flat[rng.random(len(flat)) < 0.05] += 30.0  # jumps: speeds over the limit
    has_t = rng.random(n) < timed
    times = np.full(len(flat), np.nan)
    ends = np.cumsum(lengths)
    for i in np.nonzero(has_t)[0]:
        steps = rng.choice([0.001, 0.13, 0.4, 0.41, 1.7], lengths[i])
        if lengths[i] > 2 and rng.random() < 0.2:
            steps[1] = 0.0  # two points at one time: an infinite speed
        times[ends[i] - lengths[i]:ends[i]] = rng.uniform(-50, 50) + np.cumsum(steps)
    return flat, lengths, has_t, times


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("timed", [0.0, 0.5, 1.0])
def test_resample_flat_and_speeds_as_before(seed: int, timed: float) -> None:
    rng = np.random.default_rng(seed)
    for n in (1, 2, int(rng.integers(3, 400))):
        args = (*_agents(rng, n, timed), 0.4, 8)
        _same_histories(tiling.resample_flat(*args), before.resample_flat(*args))
    # the load test's agents: one length, no timestamps
    flat = rng.normal(0, 5, (64 * 8, 2))
    args = (flat, np.full(64, 8), np.zeros(64, bool), np.full(len(flat), np.nan), 0.4, 8)
    _same_histories(tiling.resample_flat(*args), before.resample_flat(*args))


@pytest.mark.parametrize("seed", SEEDS)
def test_window_members_as_before(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    tracks = rng.uniform(-20, 50, (n, 8, 2))
    tracks[rng.random((n, 8)) < 0.2] = np.nan
    tracks[rng.random((n, 8)) < 0.05, 0] = np.nan  # one coordinate only
    window = Window(float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)))
    for assigned in (rng.random(n) < 0.5, np.ones(n, bool), np.zeros(n, bool)):
        _same(core_tiling.window_members(window, tracks, assigned),
              before.window_members(window, tracks, assigned))


@pytest.mark.parametrize("seed", SEEDS)
def test_plan_windows_as_before(seed: int) -> None:
    rng = np.random.default_rng(seed)
    spec = RasterSpec()
    for extent in (5.0, 19.0, 60.0, 200.0):
        pts = rng.uniform(-extent / 2, extent / 2, (int(rng.integers(1, 500)), 2))
        pts[: len(pts) // 3, 1] = 7.25  # a line of agents (span 0 on one axis)
        got, want = core_tiling.plan_windows(pts, spec, 3.0), before.plan_windows(pts, spec, 3.0)
        _same(got.assign, want.assign)
        assert got.windows == want.windows


@pytest.mark.parametrize("seed", SEEDS)
def test_bound_positions_as_before(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, t, step_s = int(rng.integers(1, 200)), 12, 0.4
    last = rng.normal(0, 10, (n, 2))
    r = np.arange(1, t + 1) * step_s * limits.MAX_SPEED_M_S
    scale = rng.choice([0.5, 1.0, 1.5], (n, 1, 1)) if seed % 2 else 0.3
    pos = last[:, None, :] + rng.normal(0, 1, (n, t, 2)) * r[None, :, None] * scale
    if seed % 3 == 0:  # points on the bound, just inside, just beyond
        k = rng.integers(0, t, n)
        pos[np.arange(n), k] = last + np.stack(
            [r[k] * rng.choice([1.0, 1 - 1e-12, 1 + 1e-12, 1 - 1e-9], n), np.zeros(n)], 1)
    if seed % 4 == 1:
        pos[rng.random((n, t)) < 0.05] = np.nan
        pos[rng.random((n, t)) < 0.02, 1] = np.inf
    a, b = pos.copy(), pos.copy()
    _same(limits.bound_positions(a, last, step_s), before.bound_positions(b, last, step_s))
    _same(a, b)


@pytest.mark.parametrize("over", [1.0, 1 + 1e-15, 1 + 1e-12, 1 + 1e-10, 1 - 1e-12, 1 - 1e-9])
def test_bound_positions_when_only_one_point_is_near_the_bound(over: float) -> None:
    """Every point well inside but one, on an axis at ``over`` times the bound (its |dx| + |dy|
    is its distance): the shortcut for answers within the bound must not take those beyond."""
    rng = np.random.default_rng(1)
    last = rng.normal(0, 10, (50, 2))
    pos = last[:, None, :] + rng.uniform(-1, 1, (50, 12, 2))
    r3 = 4 * 0.4 * limits.MAX_SPEED_M_S
    pos[7, 3] = last[7] + [0.0, -r3 * over]
    a, b = pos.copy(), pos.copy()
    _same(limits.bound_positions(a, last, 0.4), before.bound_positions(b, last, 0.4))
    _same(a, b)


class _Pred(StagedPredictor):
    """What merge_scene reads of a predictor: steps, and the calibrated CV covariance."""

    def __init__(self, calibrated: bool) -> None:
        self.pred_steps, self.step_s = 12, 0.4
        k = np.arange(1, 13)
        self.calibration = {"cv": {"along": (0.05 * k).tolist(), "across": (0.02 * k).tolist(),
                                   "still": (0.01 * k).tolist(), "scales": [1.3] * 12}
                            } if calibrated else None


def _scene(rng: np.random.Generator, n: int, n_windows: int
           ) -> tuple[pipeline.ScenePlan, list[WindowOutput]]:
    """A scene of ``n`` random agents over ``n_windows`` windows (each with some neighbours)
    and random window outputs: non-finite rows, lost chains, rows without a covariance."""
    flat, lengths, has_t, times = _agents(rng, n, 0.3, max_len=9)
    sp = pipeline.ScenePlan(None, [str(i) for i in range(n)],
                            tiling.resample_flat(flat, lengths, has_t, times, 0.4, 8))
    sp.assign = rng.integers(0, n_windows, n) if n_windows > 1 else np.zeros(n, np.int64)
    sp.slot = np.zeros(n, np.int64)
    outputs = []
    for w in range(n_windows):
        mine = np.nonzero(sp.assign == w)[0]
        sp.slot[mine] = np.arange(len(mine))
        m = len(mine) + (int(rng.integers(0, 5)) if n_windows > 1 else 0)  # + neighbours
        pos = sp.hist.last_m[rng.integers(0, n, m)][:, None, :] + rng.normal(0, 2, (m, 12, 2))
        conf = rng.uniform(0, 1, (m, 12))
        cov = rng.uniform(0.01, 1, (m, 12, 3)) * [1, 0.1, 1]
        if rng.random() < 0.5:
            pos[rng.random(m) < 0.1, 3] = np.nan
            conf[rng.random(m) < 0.1, 5] = np.inf
            cov[rng.random(m) < 0.1, 2] = np.nan
        lost = rng.random(m) < 0.2
        outputs.append(WindowOutput(pos, conf, lost, np.where(lost, rng.integers(0, 12, m), -1),
                                    None if rng.random() < 0.2 else cov))
    return sp, outputs


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("calibrated", [True, False])
def test_merge_scene_as_before(seed: int, calibrated: bool) -> None:
    rng = np.random.default_rng(seed)
    pred = _Pred(calibrated)
    for n, n_windows in ((1, 1), (int(rng.integers(2, 300)), 1), (int(rng.integers(3, 300)), 3)):
        sp, outputs = _scene(rng, n, n_windows)
        got, want = pipeline.merge_scene(sp, outputs, pred), before.merge_scene(sp, outputs, pred)
        for f in ("positions", "confidence", "covariance", "fallback"):
            _same(getattr(got, f), getattr(want, f))
        assert got.reasons == want.reasons and got.kinds == want.kinds


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", ["nan", "valid", "timestamps", "all observed"])
def test_binary_histories_as_before(seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    n, t = int(rng.integers(1, 300)), int(rng.integers(1, 9))
    pos = rng.normal(0, 5, (n, t, 2)).astype(np.float32)
    observed = rng.random((n, t)) < 0.7
    observed[np.arange(n), rng.integers(0, t, n)] = True
    if kind == "all observed":
        observed[:] = True
    inputs: dict[str, tuple[str, np.ndarray]] = {}
    if kind == "valid":
        pos[~observed] = rng.choice([np.nan, 1e30, 3.0], int((~observed).sum()))[:, None]
        inputs["valid"] = ("BOOL", observed)
    else:
        pos[~observed] = np.nan
    if kind == "timestamps":
        inputs["timestamps"] = ("FP64", np.cumsum(rng.uniform(0.1, 0.5, (n, t)), 1))
    inputs["positions"] = ("FP32", pos)
    _same_histories(oip_tracks.histories(inputs, 8, 0.4, 5000),
                    before.histories(inputs, 8, 0.4, 5000))


@pytest.mark.parametrize("seed", SEEDS)
def test_rasterize_as_before(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 400))
    px = rng.uniform(-30, 290, (n, 8, 2))
    px[rng.random((n, 8)) < 0.1] = np.nan
    px[rng.random((n, 8)) < 0.05, 1] = np.nan
    px[rng.random((n, 8)) < 0.02] = rng.choice([1e19, -1e19, np.inf, -np.inf, -10.5, 265.9])
    spec = RasterSpec() if seed % 2 else RasterSpec(size=128, diamond_radius=4)
    _same(rasterize(px, spec), before.rasterize(px, spec))


@pytest.mark.parametrize("seed", SEEDS)
def test_window_transforms_as_before(seed: int) -> None:
    rng = np.random.default_rng(seed)
    window = Window(float(rng.normal(0, 50)), float(rng.normal(0, 50)),
                    RasterSpec(resolution=float(rng.choice([0.1, 0.05, 0.3]))))
    for shape in ((2,), (0, 2), (5, 2), (40, 8, 2), (3, 4, 12, 2)):
        xy = rng.normal(0, 30, shape)
        xy[rng.random(shape) < 0.1] = np.nan
        xy[rng.random(shape) < 0.05] = -0.0
        _same(window.world_to_pixel(xy), before.world_to_pixel(window, xy))
        _same(window.pixel_to_world(xy), before.pixel_to_world(window, xy))
        _same(window.contains(xy, 1.5), before.contains(window, xy, 1.5))
    with pytest.raises(ValueError):  # the last axis must hold (x, y), as before
        window.world_to_pixel(np.zeros((4, 3)))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_apply_scales_as_before(dtype: type) -> None:
    rng = np.random.default_rng(0)
    cov = (rng.uniform(-1e-3, 1, (70, 12, 3)) * [1, 0.2, 1]).astype(dtype)
    scales = rng.uniform(0.5, 2, 12).tolist()
    for s in (scales, np.asarray(scales), None):
        _same(calibration.apply_scales(cov, s), before.apply_scales(cov, s))
    _same(calibration.apply_scales(cov[:1], scales), before.apply_scales(cov[:1], scales))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("radius", [0.5, 0.05, 3.0, 0.0])
def test_within_radius_as_before(dtype: type, radius: float) -> None:
    """Confidences from covariances of every size (those whose exp underflows included)."""
    rng = np.random.default_rng(3)
    var = 10.0 ** rng.uniform(-12, 3, (500, 12, 2))
    rho = rng.uniform(-0.99, 0.99, (500, 12))
    cov = np.stack([var[..., 0], rho * np.sqrt(var[..., 0] * var[..., 1]), var[..., 1]], -1)
    cov[rng.random((500, 12)) < 0.02] = np.nan
    cov = cov.astype(dtype)
    _same(calibration.within_radius(cov, radius), before.within_radius(cov, radius))
    _same(calibration.within_radius(cov), before.within_radius(cov))
