"""Planning a request (app.pipeline): PlanError's bodies, the windows of known geometry each scene
gets, who is predicted from which window and in which row, the window budget over the whole
request, and the speed check before any planning.

Histories are built by hand (:class:`app.tiling.Histories`), so every window, member list and
error below is worked out from the raster's geometry (25.6 m windows, 3 m margin, neighbours
within the 1 m diamond reach of a window's edge), not read back from the code. The merge side
is in ``test_pipeline_merge.py``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from prometheus_client import REGISTRY

from app import plan as planning
from app.lean import from_validated
from app.limits import MAX_ERRORS, error
from app.pipeline import PlanError, ScenePlan, plan_request, plan_scenes
from app.schemas import PredictRequest
from app.store import Scene
from app.tiling import Histories
from ssp.core.geometry import RasterSpec, Window
from ssp.core.tiling import TooManyWindows

SPEC = RasterSpec()  # 25.6 m windows, diamond reach 10 px = 1 m
K = np.arange(1, 13, dtype=np.float64)  # future steps 1..12
BUNDLE_WINDOW = Window(100.0, 200.0)  # [100, 125.6) x [200, 225.6)


class _Pred:
    """What the pipeline reads of a predictor. ``fallback_covariance`` is a known covariance
    per agent: ``(v, 0, 2 v)`` m^2 at step k with ``v = 0.1 k (1 + |x_now|)``."""

    def __init__(self, calibration: dict | None = None, spec: RasterSpec = SPEC,
                 step_s: float = 0.4, obs_steps: int = 8, cv_bad: float | None = None) -> None:
        self.calibration, self.spec, self.cv_bad = calibration, spec, cv_bad
        self.step_s, self.obs_steps, self.pred_steps = step_s, obs_steps, 12

    def fallback_covariance(self, tracks_m: np.ndarray) -> np.ndarray:
        v = 0.1 * K[None, :] * (1.0 + np.abs(tracks_m[:, -1, :1]))
        cov = np.stack([v, np.zeros_like(v), 2.0 * v], -1)
        if self.cv_bad is not None:
            cov[..., [0, 2]] = self.cv_bad  # xy stays 0: with inf variances the det is inf
        return cov


def fake_cv(last_x: float) -> np.ndarray:
    """``[12, 3]``: :class:`_Pred`'s fallback covariance of an agent now at ``x = last_x``."""
    v = 0.1 * K * (1.0 + abs(last_x))
    return np.stack([v, np.zeros_like(v), 2.0 * v], -1)


def walk(last: tuple[float, float], vel: tuple[float, float] = (0.1, 0.0), t: int = 8
         ) -> np.ndarray:
    """``[t, 2]``: a track walking ``vel`` metres per step, ending at ``last``."""
    k = np.arange(t - 1, -1, -1, dtype=np.float64)[:, None]
    return np.asarray(last, np.float64)[None, :] - k * np.asarray(vel, np.float64)[None, :]


def single(last: tuple[float, float], t: int = 8) -> np.ndarray:
    """``[t, 2]``: one observed point, "now"."""
    tr = np.full((t, 2), np.nan)
    tr[-1] = last
    return tr


def hist(tracks: list[np.ndarray], raw_vel: list | None = None,
         speed: list[float] | None = None) -> Histories:
    tr = np.stack(tracks)
    n = len(tr)
    raw = np.full((n, 2), np.nan) if raw_vel is None else np.asarray(raw_vel, np.float64)
    return Histories(tr, np.isfinite(tr).all(-1).sum(1), raw,
                     np.zeros(n) if speed is None else np.asarray(speed, np.float64))


def scene_plan(tracks: list[np.ndarray], scene_id: str | None = None, **kw) -> ScenePlan:
    return ScenePlan(scene_id, [f"a{i}" for i in range(len(tracks))], hist(tracks, **kw))


def model(pred: _Pred | None = None, uses_semantics: bool = False) -> SimpleNamespace:
    return SimpleNamespace(predictor=pred or _Pred(), uses_semantics=uses_semantics)


def settings(max_windows: int = 64, margin_m: float = 3.0) -> SimpleNamespace:
    return SimpleNamespace(max_windows_per_request=max_windows, window_margin_m=margin_m)


def bundle(window: Window = BUNDLE_WINDOW, channels: int = 5) -> Scene:
    sem = np.zeros((channels, window.spec.size, window.spec.size), np.float32)
    return Scene(SimpleNamespace(scene_id="plaza", window=window), sem)


def same_window(w: Window, x0: float, y0: float) -> None:
    assert w.spec == SPEC
    assert (w.x0, w.y0) == pytest.approx((x0, y0), abs=1e-9)


def sample(name: str) -> float:
    return REGISTRY.get_sample_value(name) or 0.0


# -- PlanError ------------------------------------------------------------------------------

def test_plan_error_is_a_value_error_with_one_error_in_pydantics_format() -> None:
    e = PlanError(("body", "scenes", 2, "scene_id"), "no such raster", "scene_incompatible")
    assert isinstance(e, ValueError) and str(e) == "no such raster"
    assert e.errors == [{"type": "scene_incompatible", "loc": ("body", "scenes", 2, "scene_id"),
                         "msg": "no such raster", "input": None}]
    more = [error("x", ("body",), "second"), error("y", ("body", "scenes"), "third", n=1)]
    e = PlanError(("body",), "first", "t", more)
    assert [d["msg"] for d in e.errors] == ["first", "second", "third"]
    assert e.errors[1:] == more


def test_plan_error_of_a_list_keeps_every_error_in_order() -> None:
    errs = [error("too_many_windows", ("body", "scenes", 1, "agents"), "needs 5 windows",
                  needed=5, max_windows=3),
            error("implausible_speed", ("body", "scenes", 0, "agents", 4, "positions"), "fast"),
            error("other", ("body",), "third")]
    e = PlanError.of(errs)
    assert str(e) == "needs 5 windows"
    first = e.errors[0]
    assert (first["type"], first["loc"], first["msg"], first["input"]) == (
        "too_many_windows", ("body", "scenes", 1, "agents"), "needs 5 windows", None)
    assert first == errs[0]  # its ctx too: {"needed": 5, "max_windows": 3}
    assert first["ctx"] == {"needed": 5, "max_windows": 3}
    assert e.errors[1:] == errs[1:] and len(e.errors) == 3
    one = PlanError.of(errs[1:2])
    assert len(one.errors) == 1 and one.errors[0]["msg"] == "fast"
    assert one.errors[0]["loc"] == ("body", "scenes", 0, "agents", 4, "positions")


# -- windows of one scene -------------------------------------------------------------------

def test_agents_within_one_window_get_one_window_centred_on_them() -> None:
    tracks = [walk((0.0, 0.0)), walk((10.0, -4.0)), walk((4.0, 6.0))]
    sp = scene_plan(tracks)
    count, total = sample("ssp_scene_agents_count"), sample("ssp_scene_agents_sum")
    plan = plan_scenes([sp], model(), [None], settings())
    # box (0, -4)-(10, 6): centre (5, 1), origin 12.8 m below and left of it
    assert len(sp.windows) == 1
    same_window(sp.windows[0].window, 5.0 - 12.8, 1.0 - 12.8)
    np.testing.assert_array_equal(sp.windows[0].tracks_m, np.stack(tracks))
    assert sp.windows[0].semantics is None
    assert sp.assign.tolist() == [0, 0, 0] and sp.slot.tolist() == [0, 1, 2]
    assert sp.assign.dtype == sp.slot.dtype == np.int64  # indices into the windows' rows
    assert plan.items == sp.windows and plan.groups == [0] and plan.agent_count == 3
    assert plan.scenes == [sp]
    assert sample("ssp_scene_agents_count") - count == 1
    assert sample("ssp_scene_agents_sum") - total == 3


def test_two_clusters_get_two_windows_with_the_neighbour_drawn_in_both() -> None:
    # sent as [a0, b0, a1, b1]: a near x = 0, b near x = 40; b0 walked in from x = 12
    tracks = [walk((0.0, 0.0)), walk((40.0, 0.0), vel=(4.0, 0.0)), walk((2.0, 1.0)),
              walk((42.0, 1.0))]
    sp = scene_plan(tracks)
    plan_scenes([sp], model(), [None], settings())
    # window A centred on the a box (1, 0.5), window B on the b box (41, 0.5)
    assert len(sp.windows) == 2
    same_window(sp.windows[0].window, 1.0 - 12.8, 0.5 - 12.8)
    same_window(sp.windows[1].window, 41.0 - 12.8, 0.5 - 12.8)
    assert sp.assign.tolist() == [0, 1, 0, 1]
    # A draws a0, a1, then b0 (its oldest point, x = 12, is within A's x < 13.8 + 1 m);
    # B draws b0, b1 only (a's tracks stay below x = 2)
    np.testing.assert_array_equal(sp.windows[0].tracks_m, np.stack(tracks)[[0, 2, 1]])
    np.testing.assert_array_equal(sp.windows[1].tracks_m, np.stack(tracks)[[1, 3]])
    assert sp.slot.tolist() == [0, 0, 1, 1]


@pytest.mark.parametrize("uses_semantics", [True, False])
def test_a_scene_bundle_takes_the_agents_inside_its_window_first(uses_semantics: bool) -> None:
    # in0, in1 inside [100, 125.6) x [200, 225.6); out0, out1 near (51, 206)
    tracks = [walk((110.0, 210.0)), walk((50.0, 205.0)), walk((120.0, 220.0)),
              walk((52.0, 207.0))]
    sp = scene_plan(tracks, scene_id="plaza")
    scene = bundle()
    plan = plan_scenes([sp], model(uses_semantics=uses_semantics), [scene], settings())
    assert [w.window for w in sp.windows][0] == BUNDLE_WINDOW
    same_window(sp.windows[1].window, 51.0 - 12.8, 206.0 - 12.8)
    assert sp.windows[0].semantics is (scene.semantics if uses_semantics else None)
    assert sp.windows[1].semantics is None
    assert sp.assign.tolist() == [0, 1, 0, 1] and sp.slot.tolist() == [0, 0, 1, 1]
    np.testing.assert_array_equal(sp.windows[0].tracks_m, np.stack(tracks)[[0, 2]])
    np.testing.assert_array_equal(sp.windows[1].tracks_m, np.stack(tracks)[[1, 3]])
    assert plan.groups == [0, 0]


def test_a_bundle_with_every_agent_inside_or_none_inside() -> None:
    inside = [walk((110.0, 210.0)), walk((101.0, 224.0))]
    sp = scene_plan(inside, scene_id="plaza")
    plan_scenes([sp], model(), [bundle()], settings())
    assert [w.window for w in sp.windows] == [BUNDLE_WINDOW]
    assert sp.assign.tolist() == [0, 0] and sp.slot.tolist() == [0, 1]
    outside = [walk((10.0, 10.0)), walk((14.0, 12.0))]
    sp = scene_plan(outside, scene_id="plaza")
    plan_scenes([sp], model(), [bundle()], settings())
    assert len(sp.windows) == 1  # the bundle's window holds no agent: not used
    same_window(sp.windows[0].window, 12.0 - 12.8, 11.0 - 12.8)
    assert sp.assign.tolist() == [0, 0] and sp.slot.tolist() == [0, 1]


@pytest.mark.parametrize("scene", [bundle(Window(100.0, 200.0, RasterSpec(resolution=0.05))),
                                   bundle(channels=4)], ids=["raster", "channels"])
def test_a_bundle_that_does_not_fit_the_model_is_a_scene_incompatible_error(scene) -> None:
    plans = [scene_plan([walk((1.0, 1.0))]), scene_plan([walk((110.0, 210.0))], "plaza")]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [None, scene], settings())
    w0 = scene.bundle.window
    assert e.value.errors == [{
        "type": "scene_incompatible", "loc": ("body", "scenes", 1, "scene_id"), "input": None,
        "msg": f"scene 'plaza' does not match the model's raster ({w0.spec} vs {SPEC})"}]


# -- the window budget over the request -----------------------------------------------------

def _window_error(needed: int, limit: int, scene: int) -> dict:
    return {"type": "too_many_windows", "loc": ("body", "scenes", scene, "agents"),
            "input": None, "ctx": {"needed": needed, "max_windows": limit},
            "msg": f"the request needs {needed} windows of 25.6 m, all scenes together (one per "
                   f"scene, more where agents are spread out); the limit is {limit} windows per "
                   "request"}


def test_windows_are_counted_over_all_scenes_up_to_the_limit() -> None:
    plans = [scene_plan([walk((0.0, 0.0)), walk((40.0, 0.0))]), scene_plan([walk((5.0, 5.0))])]
    plan = plan_scenes(plans, model(), [None, None], settings(max_windows=3))
    assert [len(p.windows) for p in plans] == [2, 1]
    assert plan.items == plans[0].windows + plans[1].windows
    assert plan.groups == [0, 0, 1] and plan.agent_count == 3
    # three scenes of one window each: the third is the one over a limit of 2
    plans = [scene_plan([walk((5.0 * i, 5.0))]) for i in range(3)]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [None] * 3, settings(max_windows=2))
    assert e.value.errors == [_window_error(3, 2, 2)]


def test_a_scene_spread_over_more_windows_than_are_left() -> None:
    # limit 3: scene 0 takes one; scene 1 the bundle's window and three cells 100 m apart
    far = [walk((0.0, 500.0)), walk((100.0, 500.0)), walk((200.0, 500.0))]
    plans = [scene_plan([walk((0.0, 0.0))]),
             scene_plan([walk((110.0, 210.0)), *far], scene_id="plaza")]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [None, bundle()], settings(max_windows=3))
    assert e.value.errors == [_window_error(1 + 1 + 3, 3, 1)]
    # the window planner was stopped at the one window left, not run over the whole spread
    assert isinstance(e.value.__cause__, TooManyWindows) and e.value.__cause__.limit == 1
    # with one cell fewer outside the bundle, 1 + 1 + 2 windows fit a limit of 4 exactly
    plans = [scene_plan([walk((0.0, 0.0))]),
             scene_plan([walk((110.0, 210.0)), *far[:2]], scene_id="plaza")]
    plan = plan_scenes(plans, model(), [None, bundle()], settings(max_windows=4))
    assert [len(p.windows) for p in plans] == [1, 3] and plan.groups == [0, 1, 1, 1]


@pytest.mark.parametrize("with_bundle", [False, True])
def test_a_scene_after_the_budget_is_spent_is_refused(with_bundle: bool) -> None:
    """Scene 0 takes both windows; scene 1 needs one more, planned (one cluster) or the
    bundle's own window."""
    last = (110.0, 210.0) if with_bundle else (5.0, 5.0)
    plans = [scene_plan([walk((0.0, 0.0)), walk((40.0, 0.0))]),
             scene_plan([walk(last)], scene_id="plaza" if with_bundle else None)]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [None, bundle() if with_bundle else None],
                    settings(max_windows=2))
    assert e.value.errors == [_window_error(3, 2, 1)]


# -- the speed check ------------------------------------------------------------------------

def test_too_fast_agents_of_all_scenes_are_listed_up_to_one_over_max_errors() -> None:
    plans = [scene_plan([walk((float(i), 0.0)) for i in range(15)], speed=[60.0] * 15),
             scene_plan([walk((float(i), 0.0)) for i in range(10)],
                        speed=[10.0, *[70.0] * 9])]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [None, None], settings())
    errs = e.value.errors
    assert len(errs) == MAX_ERRORS + 1 == 21
    assert [x["loc"] for x in errs] == (
        [("body", "scenes", 0, "agents", j, "positions") for j in range(15)]
        + [("body", "scenes", 1, "agents", j, "positions") for j in range(1, 7)])
    assert {x["type"] for x in errs} == {"implausible_speed"}
    assert errs[0]["msg"].startswith("the agent moves at 60 m/s between two observed points")
    assert errs[15]["msg"].startswith("the agent moves at 70 m/s")


def test_the_speed_check_comes_before_any_window_is_planned() -> None:
    plans = [scene_plan([walk((110.0, 210.0))], "plaza"),
             scene_plan([walk((0.0, 0.0)), walk((1.0, 0.0))], speed=[0.0, 51.0])]
    with pytest.raises(PlanError) as e:
        plan_scenes(plans, model(), [bundle(channels=4), None], settings(max_windows=1))
    assert [x["loc"] for x in e.value.errors] == [("body", "scenes", 1, "agents", 1,
                                                   "positions")]
    assert plans[0].windows == [] and plans[1].windows == []


# -- plan_request: the body onto the model's grid -------------------------------------------

def test_plan_request_resamples_each_agent_onto_the_models_grid() -> None:
    # "t": x = 2 t sampled every 0.25 s from t = 10 to 13; the grid of 6 points 0.5 s apart
    # ending at 13 s gives x = 21..26. "p": 8 points one step apart, the newest 6 kept; both
    # in one window (their last points 2.5 m apart).
    t = 10.0 + 0.25 * np.arange(13)
    body = {"scenes": [{"agents": [
        {"id": "t", "positions": [[2.0 * x, 1.0] for x in t], "timestamps": t.tolist()},
        {"id": "p", "positions": [[20.0 + 0.5 * j, -1.0] for j in range(8)]}]},
        {"scene_id": "plaza", "agents": [{"id": "q", "positions": [[110.0, 210.0]]}]}]}
    req = PredictRequest.model_validate(body)
    pred = _Pred(step_s=0.5, obs_steps=6)
    for r in (req, from_validated(req)):
        plan = plan_request(r, model(pred), [None, bundle()], settings())
        s0, s1 = plan.scenes
        assert (s0.scene_id, s0.ids, s1.scene_id, s1.ids) == (None, ["t", "p"], "plaza", ["q"])
        np.testing.assert_allclose(s0.hist.tracks_m[0], np.stack(
            [np.arange(21.0, 27.0), np.ones(6)], -1), atol=1e-9)
        np.testing.assert_allclose(s0.hist.tracks_m[1], np.stack(
            [20.0 + 0.5 * np.arange(2, 8), -np.ones(6)], -1), atol=1e-12)
        assert s0.hist.usable.tolist() == [6, 6] and s1.hist.usable.tolist() == [1]
        # 0.5 m per 0.5 s step: 1 m/s; "t" moves 0.5 m per 0.25 s: 2 m/s
        np.testing.assert_allclose(s0.hist.max_speed_m_s, [2.0, 1.0])
        assert [w.window for w in s1.windows] == [BUNDLE_WINDOW]
        assert plan.agent_count == 3 and plan.groups == [0, 1]


def test_budget_left_is_the_limit_less_the_windows_used() -> None:
    b = planning._Budget(5)
    assert (b.used, b.left) == (0, 5)
    b.used = 2
    assert b.left == 3
