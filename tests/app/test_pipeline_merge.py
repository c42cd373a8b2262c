"""Merging the windows' outputs into the answers (app.pipeline): rows back in request order, the
fallbacks with their reasons and known positions, the fallback covariance and the confidence
from it, the bound, the rounding, the metrics, and the response body.

The window outputs are synthetic with known values: each agent's model answer is written into
its window's row (``slot``) the way a real plan lays windows out, with a neighbour row after
the assigned agents, and every expected position is worked out from the agent's track. The
planning side and the helpers are in ``test_pipeline.py``.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import orjson
import pytest
from prometheus_client import REGISTRY
from test_pipeline import K, _Pred, fake_cv, hist, single, walk

from app.batching import JobResult
from app.pipeline import (
    REASON_NON_FINITE,
    REASON_SHORT,
    REASON_SINGLE,
    RequestPlan,
    SceneAnswer,
    ScenePlan,
    build_response,
    merge_scene,
    reason_chain_lost,
    response_body,
    serialise_response,
)
from ssp.contracts.predictor import WindowInput, WindowOutput
from ssp.core.geometry import Window

KK = K[:, None]  # [12, 1]
CALIBRATED = {"cv": {}}  # truthy: the model has a covariance; _Pred computes the CV one
LAYOUTS = ["one window", "two windows"]


def model_rows(n: int, cov: float | None = 0.25) -> dict[str, np.ndarray]:
    """Per agent, a model answer to fill in: positions, confidence, lost, lost step, cov."""
    rows = {"pos": np.zeros((n, 12, 2)), "conf": np.full((n, 12), 0.5),
            "lost": np.zeros(n, bool), "lost_step": np.full(n, -1, np.int64)}
    rows["cov"] = None if cov is None else np.tile([cov, 0.0, 2 * cov], (n, 12, 1))
    return rows


def lay_out(sp: ScenePlan, rows: dict, layout: str) -> list[WindowOutput]:
    """Windows' outputs holding ``rows``: one window with the agents in order, or two windows
    (agents alternating) each with a neighbour's row after its own agents."""
    n = len(sp.ids)
    two = layout == "two windows"
    sp.assign = np.arange(n) % 2 if two else np.zeros(n, np.int64)
    sp.slot = np.zeros(n, np.int64)
    outputs = []
    for w in range(int(sp.assign.max()) + 1):
        mine = np.flatnonzero(sp.assign == w)
        sp.slot[mine] = np.arange(len(mine))

        def take(a, fill, mine=mine):
            if a is None:
                return None
            return np.concatenate([a[mine], np.full((1, *a.shape[1:]), fill, a.dtype)]) \
                if two else a[mine].copy()

        outputs.append(WindowOutput(take(rows["pos"], 7.0), take(rows["conf"], 0.3),
                                    take(rows["lost"], False), take(rows["lost_step"], -1),
                                    take(rows["cov"], 9.0)))
    return outputs


def plan(tracks: list[np.ndarray], **kw) -> ScenePlan:
    return ScenePlan(None, [f"a{i}" for i in range(len(tracks))], hist(tracks, **kw))


def confidence_of(cov: np.ndarray) -> np.ndarray:
    """Within 0.5 m of the mean for the isotropic Gaussian of the same determinant."""
    det = cov[..., 0] * cov[..., 2] - cov[..., 1] ** 2
    return 1.0 - np.exp(-0.25 / (2.0 * np.sqrt(det)))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_model_answers_come_back_in_request_order(layout: str) -> None:
    lasts = [(1.0, 1.0), (30.0, 2.0), (3.0, 4.0), (5.0, 9.0)]
    moves = [(0.1, 0.0), (0.0, 0.2), (-0.1, 0.1), (0.05, -0.05)]
    sp = plan([walk(p) for p in lasts])
    rows = model_rows(4)
    for i, (p, d) in enumerate(zip(lasts, moves, strict=True)):
        rows["pos"][i] = np.add(p, KK * np.asarray(d))
        rows["conf"][i] = 0.9 - 0.1 * i
        rows["cov"][i] = [0.125 * (i + 1), 0.0625, 0.5]
    ans = merge_scene(sp, lay_out(sp, rows, layout), _Pred(CALIBRATED))
    np.testing.assert_allclose(ans.positions, rows["pos"], atol=1e-12)
    np.testing.assert_allclose(ans.confidence, np.repeat([[0.9], [0.8], [0.7], [0.6]], 12, 1),
                               atol=1e-12)
    assert ans.covariance.dtype == np.float32
    np.testing.assert_array_equal(ans.covariance, rows["cov"].astype(np.float32))
    assert ans.positions.dtype == np.float64 and ans.fallback.dtype == bool
    assert ans.fallback.tolist() == [False] * 4 and ans.reasons == [None] * 4
    assert ans.kinds == {"single_point": 0, "short_history": 0, "non_finite": 0,
                         "chain_lost": 0}


def test_one_window_whose_rows_are_in_another_order() -> None:
    sp = plan([walk((1.0, 1.0)), walk((2.0, 2.0)), walk((3.0, 3.0))])
    # agent 0 in row 2, agent 1 in row 0, agent 2 in row 1: none in its own row
    sp.assign, sp.slot = np.zeros(3, np.int64), np.array([2, 0, 1])
    pos = np.stack([np.add(p, KK * [0.1, 0.0]) for p in [(2.0, 2.0), (3.0, 3.0), (1.0, 1.0)]])
    out = WindowOutput(pos, np.array([[0.2], [0.3], [0.1]]).repeat(12, 1), np.zeros(3, bool),
                       np.full(3, -1))
    ans = merge_scene(sp, [out], _Pred())
    np.testing.assert_allclose(ans.positions[:, 0], [[1.1, 1.0], [2.1, 2.0], [3.1, 3.0]])
    np.testing.assert_allclose(ans.confidence[:, 0], [0.1, 0.2, 0.3])
    assert ans.covariance is None


def _fallback_scene(layout: str, calibrated: bool) -> tuple[ScenePlan, list[WindowOutput]]:
    """Seven agents: standing still, a short history, NaN positions, an infinite confidence,
    a lost chain, NaN positions of a lost chain, and one the model answers (two points)."""
    gap = walk((4.0, 4.0), (0.3, -0.1))
    gap[6] = np.nan  # the point before "now" missing: the velocity over two steps, halved
    two = walk((12.0, 0.0))
    two[:6] = np.nan
    tracks = [single((2.0, 3.0)), single((10.0, 10.0)), gap, walk((6.0, 1.0), (0.0, 0.2)),
              walk((8.0, 8.0)), walk((12.0, 4.0), (0.2, 0.2)), two]
    raw = [[np.nan, np.nan], [0.25, -0.5], *[[0.1, 0.0]] * 5]
    sp = plan(tracks, raw_vel=raw)
    rows = model_rows(7, 0.25 if calibrated else None)
    rows["pos"][:] = sp.hist.last_m[:, None, :] + KK * [0.1, 0.0]
    rows["pos"][0] = 50.0
    rows["pos"][1] = np.nan  # one point: its own fallback, whatever the model says
    rows["pos"][2, 3] = np.nan
    rows["conf"][3, 5] = np.inf
    rows["pos"][5, 0] = np.nan
    rows["pos"][6] = np.add((12.0, 0.0), KK * [0.1, 0.1])
    rows["conf"][[0, 1]] = 0.9
    rows["conf"][4] = 0.6
    rows["conf"][6] = 0.75
    rows["lost"][[0, 4, 5]] = True
    rows["lost_step"][[0, 4, 5]] = [2, 4, 0]
    return sp, lay_out(sp, rows, layout)


FALLBACK_POSITIONS = np.stack([
    np.broadcast_to([2.0, 3.0], (12, 2)), np.add((10.0, 10.0), KK * [0.25, -0.5]),
    np.add((4.0, 4.0), KK * [0.3, -0.1]), np.add((6.0, 1.0), KK * [0.0, 0.2]),
    np.add((8.0, 8.0), KK * [0.1, 0.0]), np.add((12.0, 4.0), KK * [0.2, 0.2]),
    np.add((12.0, 0.0), KK * [0.1, 0.1])])
FALLBACK_REASONS = [REASON_SINGLE, REASON_SHORT, REASON_NON_FINITE, REASON_NON_FINITE,
                    "chain lost at step 5 of 12: constant velocity from there",
                    REASON_NON_FINITE, None]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_fallbacks_known_positions_reasons_and_zero_confidence(layout: str) -> None:
    sp, outputs = _fallback_scene(layout, calibrated=False)
    ans = merge_scene(sp, outputs, _Pred())
    np.testing.assert_allclose(ans.positions, FALLBACK_POSITIONS, atol=1e-9)
    np.testing.assert_array_equal(ans.confidence[:, 0], [0, 0, 0, 0, 0.6, 0, 0.75])
    assert (ans.confidence == ans.confidence[:, :1]).all()
    assert ans.reasons == FALLBACK_REASONS
    assert ans.fallback.tolist() == [True] * 6 + [False]
    assert ans.kinds == {"single_point": 1, "short_history": 1, "non_finite": 3,
                         "chain_lost": 1}
    assert ans.covariance is None


@pytest.mark.parametrize("layout", LAYOUTS)
def test_fallbacks_get_the_cv_covariance_and_their_confidence_from_it(layout: str) -> None:
    sp, outputs = _fallback_scene(layout, calibrated=True)
    ans = merge_scene(sp, outputs, _Pred(CALIBRATED))
    np.testing.assert_allclose(ans.positions, FALLBACK_POSITIONS, atol=1e-9)
    want_cov = np.stack([fake_cv(x) for x in sp.hist.last_m[:6, 0]]
                        + [np.tile([0.25, 0.0, 0.5], (12, 1))])
    np.testing.assert_allclose(ans.covariance, want_cov, rtol=1e-6)
    want_conf = confidence_of(want_cov)
    want_conf[6] = 0.75  # the model's own
    np.testing.assert_allclose(ans.confidence, want_conf, atol=5e-5 + 1e-12)
    assert ans.reasons == FALLBACK_REASONS


@pytest.mark.parametrize("layout", LAYOUTS)
def test_rows_without_a_model_covariance_get_the_cv_one(layout: str) -> None:
    """Agents the model answers but without (or with a non-finite) covariance get the CV one
    and its confidence; they stay model answers."""
    lasts = [(0.0, 0.0), (3.0, 1.0), (-5.0, 2.0), (8.0, -3.0)]
    sp = plan([walk(p) for p in lasts])
    rows = model_rows(4)
    rows["pos"][:] = np.asarray(lasts)[:, None, :] + KK * [0.1, 0.0]
    rows["conf"][:] = 0.7
    rows["cov"][2, 7, 1] = np.nan
    outputs = lay_out(sp, rows, layout)
    ans = merge_scene(sp, outputs, _Pred(CALIBRATED))
    cv = {i: fake_cv(lasts[i][0]) for i in range(4)}
    model_cov = np.tile([0.25, 0.0, 0.5], (12, 1))
    want = [model_cov, model_cov, cv[2], model_cov]  # only agent 2's row is not finite
    np.testing.assert_allclose(ans.covariance, np.stack(want), rtol=1e-6)
    np.testing.assert_allclose(ans.confidence[2], confidence_of(cv[2]), atol=5e-5 + 1e-12)
    assert (ans.confidence[[0, 1, 3]] == 0.7).all()
    outputs[0].covariance_m2 = None  # window 0 (every agent, or agents 0 and 2): none at all
    ans = merge_scene(sp, outputs, _Pred(CALIBRATED))
    mine = sp.assign == 0
    for i in range(4):
        want_i = cv[i] if mine[i] or i == 2 else model_cov
        np.testing.assert_allclose(ans.covariance[i], want_i, rtol=1e-6)
    assert ans.fallback.tolist() == [False] * 4 and ans.reasons == [None] * 4


@pytest.mark.parametrize("layout", LAYOUTS)
def test_an_uncalibrated_model_answers_without_covariance(layout: str) -> None:
    sp = plan([walk((1.0, 1.0)), single((4.0, 4.0))])
    rows = model_rows(2)  # with covariances, which an uncalibrated model's answer leaves out
    rows["pos"][:] = sp.hist.last_m[:, None, :]
    ans = merge_scene(sp, lay_out(sp, rows, layout), _Pred(None))
    assert ans.covariance is None and ans.reasons == [None, REASON_SINGLE]


def test_answers_beyond_the_speed_bound_are_pulled_back() -> None:
    """A model answer 1000 m away: at step k it is put k * 0.4 s * 50 m/s from "now", on the
    way there; the agent stays a model answer."""
    sp = plan([walk((0.0, 0.0)), walk((5.0, 5.0))])
    rows = model_rows(2, None)
    rows["pos"][0] = [1000.0, 0.0]
    rows["pos"][1] = np.add((5.0, 5.0), KK * [0.1, 0.0])
    ans = merge_scene(sp, lay_out(sp, rows, "one window"), _Pred(step_s=0.4))
    np.testing.assert_allclose(ans.positions[0], np.stack([20.0 * K, np.zeros(12)], -1))
    np.testing.assert_allclose(ans.positions[1], rows["pos"][1])
    assert ans.fallback.tolist() == [False, False]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_answers_are_rounded_and_clipped_and_the_outputs_left_as_they_are(layout: str) -> None:
    sp = plan([walk((1.0, 1.0)), walk((2.0, 2.0))])
    rows = model_rows(2)
    rows["pos"][:] = [1.123456, 2.987654]
    rows["conf"][:, :5] = [1.00004, 0.56789, -0.001, 1.2, 0.12344]
    outputs = lay_out(sp, rows, layout)
    before = [(o.positions_m.copy(), o.confidence.copy(), o.covariance_m2.copy())
              for o in outputs]
    ans = merge_scene(sp, outputs, _Pred(CALIBRATED))
    np.testing.assert_array_equal(ans.positions, np.broadcast_to([1.1235, 2.9877], (2, 12, 2)))
    np.testing.assert_array_equal(ans.confidence[:, :6], [[1.0, 0.5679, 0.0, 1.0, 0.1234, 0.5]]
                                  * 2)
    for o, (p, c, v) in zip(outputs, before, strict=True):
        np.testing.assert_array_equal(o.positions_m, p)
        np.testing.assert_array_equal(o.confidence, c)
        np.testing.assert_array_equal(o.covariance_m2, v)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_fallback_covariance_that_is_not_finite_is_an_error(bad: float) -> None:
    """NaN: the confidence from it is NaN too; inf: its confidence is 0, only the covariance
    is not finite."""
    sp = plan([single((1.0, 1.0))])
    outputs = lay_out(sp, model_rows(1), "one window")
    with pytest.raises(RuntimeError) as e:
        merge_scene(sp, outputs, _Pred(CALIBRATED, cv_bad=bad))
    assert str(e.value) == "non-finite prediction left after the fallbacks"


def test_reason_of_a_lost_chain_counts_steps_from_one() -> None:
    assert reason_chain_lost(0, 12) == "chain lost at step 1 of 12: constant velocity from there"
    assert reason_chain_lost(11, 8) == "chain lost at step 12 of 8: constant velocity from there"


def _value(name: str, **labels: str) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def _dummy_windows(n: int) -> list[WindowInput]:
    return [WindowInput(Window(0.0, 0.0), np.zeros((1, 8, 2))) for _ in range(n)]


def test_build_response_merges_each_scene_from_its_own_windows_and_counts_them() -> None:
    """Scene 0 over two windows, scene 1 over the third (its second agent a single point),
    scene 2 over the fourth: each scene's answers come from its own slice of the outputs."""
    s0 = plan([walk((1.0, 1.0)), walk((40.0, 1.0))])
    r0 = model_rows(2, None)
    r0["pos"][:] = s0.hist.last_m[:, None, :] + KK * [0.1, 0.0]
    out0 = lay_out(s0, r0, "two windows")
    s1 = plan([walk((5.0, 5.0)), single((6.0, 6.0))])
    r1 = model_rows(2, None)
    r1["pos"][:] = s1.hist.last_m[:, None, :] + KK * [0.0, -0.1]
    out1 = lay_out(s1, r1, "one window")
    s2 = plan([walk((-3.0, 2.0))])
    r2 = model_rows(1, None)
    r2["pos"][:] = np.add((-3.0, 2.0), KK * [-0.1, 0.0])
    out2 = lay_out(s2, r2, "one window")
    s0.windows, s1.windows, s2.windows = _dummy_windows(2), _dummy_windows(1), _dummy_windows(1)
    req = RequestPlan([s0, s1, s2], s0.windows + s1.windows + s2.windows, [0, 0, 1, 2], 5)
    result = JobResult([*out0, *out1, *out2], {}, {})
    model = SimpleNamespace(predictor=_Pred(), ref=lambda: {"name": "m"})
    names = [("ssp_predictions_total", {"source": s}) for s in ("model", "fallback")] + [
        ("ssp_fallbacks_total", {"reason": r})
        for r in ("single_point", "short_history", "chain_lost", "non_finite")]
    before = [_value(n, **lb) for n, lb in names]
    body = orjson.loads(serialise_response(build_response(req, result, model,
                                                          time.perf_counter())))
    counted = [_value(n, **lb) - b for (n, lb), b in zip(names, before, strict=True)]
    assert counted == [4, 1, 1, 0, 0, 0]
    a0, a1 = body["scenes"][0]["agents"]
    np.testing.assert_allclose(a0["positions"], np.add((1.0, 1.0), KK * [0.1, 0.0]))
    np.testing.assert_allclose(a1["positions"], np.add((40.0, 1.0), KK * [0.1, 0.0]))
    b0, b1 = body["scenes"][1]["agents"]
    np.testing.assert_allclose(b0["positions"], np.add((5.0, 5.0), KK * [0.0, -0.1]))
    assert b0["source"] == "model" and b1["reason"] == REASON_SINGLE
    np.testing.assert_allclose(b1["positions"], [[6.0, 6.0]] * 12)
    (c0,) = body["scenes"][2]["agents"]
    np.testing.assert_allclose(c0["positions"], np.add((-3.0, 2.0), KK * [-0.1, 0.0]))
    assert body["agent_count"] == 5 and body["model"] == {"name": "m"}
    assert [s["windows"] for s in body["scenes"]] == [2, 1, 1]


def _answer(pos, conf, cov, reasons) -> SceneAnswer:
    fb = np.array([r is not None for r in reasons])
    return SceneAnswer(np.asarray(pos, np.float64), np.asarray(conf, np.float64),
                       None if cov is None else np.asarray(cov, np.float32), fb, reasons, {})


def test_response_body_known_values_and_timings() -> None:
    s0 = ScenePlan("s0", ["a", "b"], hist([walk((0.0, 0.0))] * 2))
    s1 = ScenePlan(None, ["c"], hist([walk((0.0, 0.0))]))
    s0.windows, s1.windows = _dummy_windows(2), _dummy_windows(1)
    req = RequestPlan([s0, s1], s0.windows + s1.windows, [0, 0, 1], 3)
    cov = [[[0.25, 0.0, 0.5]] * 2, [[1.5, -0.25, 2.0]] * 2]
    answers = [_answer([[[1.5, 2.0], [1.75, 2.25]], [[3.0, 4.0], [3.5, 4.5]]],
                       [[0.5, 0.25], [0.0, 0.0]], cov, [None, "why"]),
               _answer([[[-1.0, 0.5], [-2.0, 1.0]]], [[0.75, 0.125]], None, [None])]
    result = JobResult([], {"queue": 4.44449, "rasterise": 1.0004, "forward": 2.0006},
                       {0: {"rasterise": 1.0004, "forward": 2.0004, "decode": 3.0004}})
    model = SimpleNamespace(ref=lambda: {"name": "m", "version": "v"})
    t_start = time.perf_counter() - 2.0
    t0 = time.perf_counter()
    body = orjson.loads(serialise_response(response_body(req, answers, result, model, t_start)))
    t1 = time.perf_counter()
    total = body["timing_ms"].pop("total")
    assert round((t0 - t_start) * 1e3, 3) <= total <= round((t1 - t_start) * 1e3, 3)
    assert body == {
        "model": {"name": "m", "version": "v"}, "agent_count": 3,
        "timing_ms": {"queue": 4.444, "rasterise": 1.0, "forward": 2.001, "decode": 0.0},
        "scenes": [
            {"scene_id": "s0", "windows": 2,
             "timing_ms": {"rasterise": 1.0, "forward": 2.0, "decode": 3.0, "total": 6.001},
             "agents": [
                 {"id": "a", "positions": [[1.5, 2.0], [1.75, 2.25]], "confidence": [0.5, 0.25],
                  "covariance": cov[0], "source": "model", "reason": None},
                 {"id": "b", "positions": [[3.0, 4.0], [3.5, 4.5]], "confidence": [0.0, 0.0],
                  "covariance": cov[1], "source": "fallback", "reason": "why"}]},
            {"scene_id": None, "windows": 1,
             "timing_ms": {"rasterise": 0.0, "forward": 0.0, "decode": 0.0, "total": 0.0},
             "agents": [{"id": "c", "positions": [[-1.0, 0.5], [-2.0, 1.0]],
                         "confidence": [0.75, 0.125], "covariance": None, "source": "model",
                         "reason": None}]}]}
