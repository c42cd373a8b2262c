"""Windows of different crowds in one forward batch, for every model kind the store ships
(app.batching with the predictors' own collate / split).

Each job is held in the queue until all are in, so they share one batch; every window's answer
must equal the answer of the same window predicted alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from prometheus_client import REGISTRY

from app.batching import Batcher
from ssp.contracts.predictor import WindowInput
from ssp.core.geometry import Window
from ssp.registry import load_predictor

STORE = Path(__file__).resolve().parents[2] / "model_store"
# one shipped model of each kind: agent read-out, the paper's fields (I4: semantics), Social-LSTM
MODELS = ["ssp-all", "ssp-i4-eth", "slstm-all"]
TOL_M = 1e-4


@pytest.fixture(scope="module", params=MODELS)
def shipped(request: pytest.FixtureRequest):
    return load_predictor(STORE / request.param)


def crowd(n: int, seed: int, partial: bool = False) -> WindowInput:
    """``n`` walkers around the window's centre at 1.3 m/s in random directions; with
    ``partial`` every third agent has only its last two points and every fifth one point."""
    rng = np.random.default_rng(seed)
    w = Window(0.0, 0.0)
    start = rng.uniform(-12.0, 12.0, (n, 2)) + w.center
    heading = rng.uniform(0.0, 2 * np.pi, n)
    vel = 0.52 * np.stack([np.cos(heading), np.sin(heading)], -1)
    tracks = start[:, None] + vel[:, None] * np.arange(8)[None, :, None]
    if partial:
        tracks[::3, :6] = np.nan
        tracks[::5, :7] = np.nan
    return WindowInput(w, tracks)


def _forwards() -> float:
    return REGISTRY.get_sample_value("ssp_batch_windows_count") or 0.0


def assert_same_answer(got, want) -> None:
    """Two WindowOutputs of the same window agree within TOL_M (and their other fields)."""
    assert got.positions_m.shape == want.positions_m.shape
    np.testing.assert_allclose(got.positions_m, want.positions_m, atol=TOL_M, rtol=0)
    np.testing.assert_allclose(got.confidence, want.confidence, atol=1e-4, rtol=0)
    np.testing.assert_array_equal(got.lost, want.lost)
    np.testing.assert_array_equal(got.lost_step, want.lost_step)
    if want.covariance_m2 is None:
        assert got.covariance_m2 is None
    else:
        np.testing.assert_allclose(got.covariance_m2, want.covariance_m2, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("sizes", [(2, 3), (1, 7, 3, 2), (13, 1)])
def test_jobs_of_different_crowds_share_one_forward(shipped, sizes) -> None:
    b = Batcher(shipped, max_windows=16, max_wait_s=0.05, name=f"t-crowds-{shipped.name}")
    b.start()
    try:
        items = [crowd(n, seed) for seed, n in enumerate(sizes)]
        before = _forwards()
        with b.paused():
            futs = [b.submit([it], [0]) for it in items]
        res = [f.result(timeout=60) for f in futs]
        assert _forwards() - before == 1  # one batch carried every job
        for r, it in zip(res, items, strict=True):
            assert_same_answer(r.outputs[0], shipped.predict([it]).windows[0])
    finally:
        b.stop()


def test_one_job_of_several_scenes_and_partial_tracks(shipped) -> None:
    """Several scenes of one request (groups) with different crowds and one- and two-point
    agents in one batch."""
    b = Batcher(shipped, max_windows=16, max_wait_s=0.0, name=f"t-scenes-{shipped.name}")
    b.start()
    try:
        items = [crowd(5, 10, partial=True), crowd(2, 11), crowd(9, 12, partial=True)]
        res = b.submit(items, [0, 1, 2]).result(timeout=60)
        for got, it in zip(res.outputs, items, strict=True):
            assert_same_answer(got, shipped.predict([it]).windows[0])
    finally:
        b.stop()


def test_a_batch_split_over_forwards_keeps_each_crowd(shipped) -> None:
    """max_windows 2: five windows of 4, 1, 6, 2, 3 agents in three scenes over three batches,
    each batch holding windows of two scenes."""
    b = Batcher(shipped, max_windows=2, max_wait_s=0.0, name=f"t-split-{shipped.name}")
    b.start()
    try:
        items = [crowd(n, 20 + n) for n in (4, 1, 6, 2, 3)]
        res = b.submit(items, [0, 1, 1, 2, 2]).result(timeout=60)  # batches straddle scenes
        for got, it in zip(res.outputs, items, strict=True):
            assert got.positions_m.shape[0] == len(it.tracks_m)
            assert_same_answer(got, shipped.predict([it]).windows[0])
    finally:
        b.stop()
