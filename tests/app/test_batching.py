"""Dynamic batching: coalescing, splitting, bounded queue, cancellation (app.batching)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import REGISTRY

from app.batching import Batcher, QueueFull, on_torch_thread
from ssp.contracts.predictor import WindowInput
from ssp.core.geometry import Window
from ssp.models.ssp.predictor import FieldPredictor


@pytest.fixture(scope="module")
def predictor(model_store: Path) -> FieldPredictor:
    return FieldPredictor.load(model_store / "ssp-all")


def _item(x: float, n: int = 2) -> WindowInput:
    tracks = np.stack([np.linspace(x - 2.1, x, 8), np.full(8, 10.0)], -1)[None].repeat(n, 0)
    tracks[:, :, 1] += np.arange(n)[:, None] * 3.0
    return WindowInput(Window(0.0, 0.0), tracks)


def _batches() -> tuple[float, float]:
    return (REGISTRY.get_sample_value("ssp_batch_windows_count") or 0.0,
            REGISTRY.get_sample_value("ssp_batch_windows_sum") or 0.0)


def test_concurrent_jobs_are_coalesced_into_one_forward(predictor) -> None:
    b = Batcher(predictor, max_windows=16, max_wait_s=0.05, name="t-coalesce")
    b.start()
    try:
        c0, s0 = _batches()
        with b.paused():
            t_before = time.perf_counter()
            futs = [b.submit([_item(5.0 + i)], [0]) for i in range(3)]
            t_after = time.perf_counter()
            time.sleep(0.02)  # held in the queue at least this long
            t_release = time.perf_counter()
        res = [f.result(timeout=30) for f in futs]
        t_done = time.perf_counter()
        c1, s1 = _batches()
        assert (c1 - c0, s1 - s0) == (1, 3)
        assert len({r.timing_ms["forward"] for r in res}) == 1  # the same forward pass
        direct = predictor.predict([_item(5.0 + i) for i in range(3)])
        for r, want in zip(res, direct.windows, strict=True):
            np.testing.assert_allclose(r.outputs[0].positions_m, want.positions_m)
            # submitted before t_after, run after t_release, answered before t_done
            assert (t_release - t_after) * 1e3 <= r.timing_ms["queue"]
            assert r.timing_ms["queue"] <= (t_done - t_before) * 1e3
    finally:
        b.stop()


def test_a_job_larger_than_the_batch_is_split_in_order(predictor) -> None:
    b = Batcher(predictor, max_windows=2, max_wait_s=0.0, name="t-split")
    b.start()
    try:
        c0, s0 = _batches()
        items = [_item(4.0 + 2 * i, n=1 + i) for i in range(5)]
        res = b.submit(items, [0, 0, 1, 1, 1]).result(timeout=30)
        c1, s1 = _batches()
        assert (c1 - c0, s1 - s0) == (3, 5)
        direct = predictor.predict(items)
        assert len(res.outputs) == 5
        for got, want in zip(res.outputs, direct.windows, strict=True):
            np.testing.assert_allclose(got.positions_m, want.positions_m)
        assert set(res.group_timing_ms) == {0, 1}
        assert res.group_timing_ms[1]["forward"] > 0
    finally:
        b.stop()


def test_without_coalescing_each_job_gets_its_own_forward(predictor) -> None:
    b = Batcher(predictor, max_windows=16, max_wait_s=0.05, coalesce=False, name="t-off")
    b.start()
    try:
        c0, _ = _batches()
        with b.paused():
            futs = [b.submit([_item(6.0)]) for _ in range(3)]
        for f in futs:
            f.result(timeout=30)
        assert _batches()[0] - c0 == 3
    finally:
        b.stop()


def test_bounded_queue_cancellation_and_stop(predictor) -> None:
    b = Batcher(predictor, queue_size=2, name="t-queue")
    b.start()
    with b.paused():
        f1 = b.submit([_item(5.0)])
        f2 = b.submit([_item(6.0)])
        with pytest.raises(QueueFull):
            b.submit([_item(7.0)])
        assert b.depth == 2
        Batcher.cancel(f1)
        _, s0 = _batches()  # read while the worker is held (it may run f2 once released)
    assert len(f2.result(timeout=30).outputs) == 1
    assert f1.cancelled()
    assert _batches()[1] - s0 == 1  # the abandoned job's window never ran
    with b.paused():
        f3 = b.submit([_item(5.0)])
        b.stop()
    with pytest.raises(RuntimeError, match="shutting down"):
        f3.result(timeout=5)


class _ThreadRecorder:
    """Wraps a predictor and records the thread each stage runs on."""

    def __init__(self, inner: FieldPredictor) -> None:
        self.inner, self.threads = inner, set()

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def _note(self) -> None:
        self.threads.add(threading.current_thread().name)

    def rasterise(self, items):
        self._note()
        return self.inner.rasterise(items)

    def forward(self, *a):
        self._note()
        return self.inner.forward(*a)

    def decode(self, items, *a):
        self._note()
        return self.inner.decode(items, *a)


def test_every_models_batches_run_on_the_one_torch_thread(predictor) -> None:
    """Two models' batch workers hand their stages to the same torch thread (two live torch
    threads make libgomp stop spinning and the forward ~2.7x slower; see app.batching)."""
    recs = [_ThreadRecorder(predictor), _ThreadRecorder(predictor)]
    workers = [Batcher(r, name=f"t-thread-{i}") for i, r in enumerate(recs)]
    for b in workers:
        b.start()
    try:
        direct = predictor.predict([_item(6.0)]).windows[0]
        for b in workers:
            got = b.submit([_item(6.0)], [0]).result(timeout=30).outputs[0]
            np.testing.assert_allclose(got.positions_m, direct.positions_m)
    finally:
        for b in workers:
            b.stop()
    names = recs[0].threads | recs[1].threads
    assert len(names) == 1 and next(iter(names)).startswith("torch")
    assert on_torch_thread(lambda: threading.current_thread().name) in names


class _Failing:
    """Wraps a predictor; its forward raises while ``fail`` is set (a broken model)."""

    def __init__(self, inner: FieldPredictor) -> None:
        self.inner, self.fail, self.calls = inner, True, 0

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def forward(self, *a):
        self.calls += 1
        if self.fail:
            raise RuntimeError("forward exploded")
        return self.inner.forward(*a)


def test_a_batch_whose_forward_raises_fails_every_job_in_it_and_keeps_serving(predictor) -> None:
    """Each job of the failed batch gets the model's exception at once (not a hang until the
    route's timeout); the worker lives on and answers the next job."""
    failing = _Failing(predictor)
    b = Batcher(failing, max_windows=16, max_wait_s=0.05, name="t-raise")
    b.start()
    try:
        with b.paused():
            futs = [b.submit([_item(5.0 + i)], [0]) for i in range(2)]
        for f in futs:
            with pytest.raises(RuntimeError, match="forward exploded"):
                f.result(timeout=10)
        assert failing.calls == 1  # both jobs rode in the one failed batch
        failing.fail = False
        got = b.submit([_item(6.0)], [0]).result(timeout=10).outputs[0]
        np.testing.assert_allclose(got.positions_m,
                                   predictor.predict([_item(6.0)]).windows[0].positions_m)
    finally:
        b.stop()


class _Stepped:
    """Wraps a predictor, records when each batch starts rasterising, and holds the second
    batch at least ``MIN_HOLD_S`` and until ``hold_s`` after the first batch's start, so later
    batches start measurably after the first."""

    MIN_HOLD_S = 0.02

    def __init__(self, inner: FieldPredictor) -> None:
        self.inner, self.starts, self.hold_s = inner, [], 0.0

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def rasterise(self, items):
        now = time.perf_counter()
        self.starts.append(now)
        if len(self.starts) == 2:
            until = max(self.starts[0] + self.hold_s, now + self.MIN_HOLD_S)
            while time.perf_counter() <= until:
                time.sleep(0.001)
        return self.inner.rasterise(items)


def test_queue_time_of_a_split_job_is_measured_to_its_first_batch(predictor) -> None:
    """A 3-window job in batches of 1: ``queue`` is submit -> the start of the first batch,
    not of a later one. Bounds from clocks read around submit and in the batches: the job was
    submitted between ``t_before`` and ``t_after`` and its first batch started before the
    first ``rasterise`` call; the second batch is held until more than ``t_after - t_before``
    after that, so a queue time measured to a later batch exceeds the upper bound."""
    stepped = _Stepped(predictor)
    b = Batcher(stepped, max_windows=1, max_wait_s=0.0, name="t-split-queue")
    b.start()
    try:
        with b.paused():
            t_before = time.perf_counter()
            fut = b.submit([_item(4.0), _item(6.0), _item(8.0)], [0, 0, 0])
            t_after = time.perf_counter()
            stepped.hold_s = (t_after - t_before) + 0.005
            time.sleep(0.01)
            t_release = time.perf_counter()
        res = fut.result(timeout=30)
    finally:
        b.stop()
    assert len(stepped.starts) == 3
    queue = res.timing_ms["queue"]
    assert queue <= (stepped.starts[0] - t_before) * 1e3 + 1e-6
    assert queue >= (t_release - t_after) * 1e3
    # stage times add up over the batches: the hold is inside the second batch's rasterise
    assert res.timing_ms["rasterise"] >= _Stepped.MIN_HOLD_S * 1e3
    assert len(res.outputs) == 3
