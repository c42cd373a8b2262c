"""Dynamic batching: coalescing, splitting, bounded queue, cancellation (app.batching)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from prometheus_client import REGISTRY

from app.batching import Batcher, QueueFull, on_torch_thread
from ssp.contracts.predictor import StagedPredictor, WindowInput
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


# -- the bookkeeping on a fake model and a fake clock (no torch model, no real timing) --------

class _Clock:
    """A clock only the fake model's stages move: rasterise 2 ms, forward 7 ms, decode 3 ms a
    window; so every timing the batcher reports has a known value."""

    def __init__(self) -> None:
        self.now = 1000.0

    def perf_counter(self) -> float:
        return self.now


class _Fake(StagedPredictor):
    """A staged model whose windows are numbers: rasterise packs them in a tensor, forward maps
    ``w`` to ``(10 w, w + 0.5)``, decode answers ``(w, 10 w, w + 0.5)`` (so a window decoded
    with another window's slice of the forward shows). ``gate``: rasterise waits for it."""

    def __init__(self, clock: _Clock | None = None) -> None:
        self.clock, self.batches, self.segments, self.fail = clock, [], [], False
        self.drop = False
        self.entered, self.gate = threading.Event(), None

    def _tick(self, s: float) -> None:
        if self.clock is not None:
            self.clock.now += s

    def rasterise(self, items):
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(10)
        self.segments.append(list(items))
        self._tick(2e-3 * len(items))
        t = torch.tensor(items, dtype=torch.float64)
        return t, t.clone(), t.clone()

    def forward(self, occ, sem, lobs):
        self.batches.append(occ.tolist())
        self._tick(7e-3)
        if self.fail:
            raise RuntimeError("forward exploded")
        return occ * 10, lobs + 0.5

    def decode(self, items, loc, assoc):
        self._tick(3e-3 * len(items))
        out = [(w, float(a), float(b)) for w, a, b in zip(items, loc, assoc, strict=True)]
        return out[:-1] if self.drop else out


def _want(items) -> list:
    return [(w, 10.0 * w, w + 0.5) for w in items]


def _gauge(name: str, model: str) -> float | None:
    return REGISTRY.get_sample_value(name, {"model": model})


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    from app import batching

    c = _Clock()
    monkeypatch.setattr(batching, "time", c)
    return c


def _ms(d: dict) -> dict:
    return {k: round(v, 6) for k, v in d.items()}


def test_timings_of_a_job_split_over_batches_and_its_groups(clock) -> None:
    """17 windows (scene 0: 10, scene 1: 7) with the default 16 windows per forward: batches of
    16 and 1; the job's stage times are summed over both batches, each scene's rasterise and
    decode are its own windows' and its forward that of the batches it rode in; ``queue`` ends
    at the first batch's start."""
    fake = _Fake(clock)
    b = Batcher(fake, max_wait_s=0.0, name="t-clock-split")
    b.start()
    try:
        c0, s0 = _batches()
        scenes0 = REGISTRY.get_sample_value("ssp_batch_scenes_sum") or 0.0
        with b.paused():
            fut = b.submit(list(range(17)), [0] * 10 + [1] * 7)
            clock.now += 0.05  # 50 ms in the queue
        res = fut.result(timeout=10)
    finally:
        b.stop()
    assert fake.batches == [list(map(float, range(16))), [16.0]]
    assert fake.segments == [list(range(10)), list(range(10, 16)), [16]]  # one per scene
    assert res.outputs == _want(range(17))
    assert _ms(res.timing_ms) == {"queue": 50.0, "rasterise": 34.0, "forward": 14.0,
                                  "decode": 51.0}
    assert {g: _ms(t) for g, t in res.group_timing_ms.items()} == {
        0: {"rasterise": 20.0, "forward": 7.0, "decode": 30.0},
        1: {"rasterise": 14.0, "forward": 14.0, "decode": 21.0}}
    assert _batches() == (c0 + 2, s0 + 17)
    assert REGISTRY.get_sample_value("ssp_batch_scenes_sum") == scenes0 + 3  # 2 scenes, then 1


def test_timings_of_jobs_sharing_one_batch(clock) -> None:
    """Two jobs in one forward: each gets the whole batch's stage times (the time it waited for
    each stage), each scene only its own windows' rasterise and decode; a job submitted without
    groups is scene 0; the queue-depth gauge counts the waiting jobs."""
    fake = _Fake(clock)
    b = Batcher(fake, max_windows=16, max_wait_s=0.0, queue_size=5, name="t-clock-share")
    assert _gauge("ssp_queue_capacity", "t-clock-share") == 5
    b.start()
    try:
        with b.paused():
            fx = b.submit([1, 2, 3], [0, 4, 4])
            fy = b.submit([7])
            assert _gauge("ssp_queue_depth", "t-clock-share") == 2 and b.depth == 2
            clock.now += 0.005
        x, y = fx.result(timeout=10), fy.result(timeout=10)
    finally:
        b.stop()
    assert fake.batches == [[1.0, 2.0, 3.0, 7.0]]
    assert fake.segments == [[1], [2, 3], [7]]  # per job and scene
    assert x.outputs == _want([1, 2, 3]) and y.outputs == _want([7])
    stage = {"queue": 5.0, "rasterise": 8.0, "forward": 7.0, "decode": 12.0}
    assert _ms(x.timing_ms) == stage and _ms(y.timing_ms) == stage
    assert {g: _ms(t) for g, t in x.group_timing_ms.items()} == {
        0: {"rasterise": 2.0, "forward": 7.0, "decode": 3.0},
        4: {"rasterise": 4.0, "forward": 7.0, "decode": 6.0}}
    assert {g: _ms(t) for g, t in y.group_timing_ms.items()} == {
        0: {"rasterise": 2.0, "forward": 7.0, "decode": 3.0}}
    assert _gauge("ssp_queue_depth", "t-clock-share") == 0


def test_an_empty_job_is_answered_at_once_with_zero_timings() -> None:
    b = Batcher(_Fake(), name="t-empty")  # not even started
    res = b.submit([]).result(timeout=0)
    assert res.outputs == [] and res.group_timing_ms == {}
    assert res.timing_ms == {"queue": 0.0, "rasterise": 0.0, "forward": 0.0, "decode": 0.0}
    assert b.depth == 0


def test_defaults_queue_of_64_and_the_worker_thread() -> None:
    """By default 64 jobs may wait (the 65th is refused naming the model), the worker is a
    daemon thread ``batcher-<name>`` (a process that never stops it still exits), and stop()
    fails the queued jobs, twice as well as once."""
    b = Batcher(_Fake())
    assert _gauge("ssp_queue_capacity", "model") == 64
    b.start()
    try:
        (worker,) = [t for t in threading.enumerate() if t.name == "batcher-model"]
        daemon = worker.daemon
        with b.paused():
            futs = [b.submit([i]) for i in range(64)]
            assert b.full and _gauge("ssp_queue_depth", "model") == 64
            with pytest.raises(QueueFull, match=r"^model 'model': 64 requests queued$"):
                b.submit([64])
            b.stop()
    finally:
        b.stop()
    assert daemon and not worker.is_alive()
    for f in futs:
        with pytest.raises(RuntimeError, match=r"^service is shutting down$"):
            f.result(timeout=0)
    b.stop()  # again: nothing to do


def test_stop_without_a_worker_fails_the_queued_jobs() -> None:
    b = Batcher(_Fake(), name="t-never-started")
    fut = b.submit([1])
    b.stop()
    with pytest.raises(RuntimeError, match=r"^service is shutting down$"):
        fut.result(timeout=0)


def test_a_lone_job_waits_only_max_wait_for_company() -> None:
    """The default wait for more jobs is 2 ms: a job alone in the queue starts at once; and a
    job that fills the batch does not wait at all, however long ``max_wait_s``."""
    b = Batcher(_Fake(), max_windows=4, name="t-lone")
    b.start()
    try:
        res = b.submit([3]).result(timeout=30)
    finally:
        b.stop()
    assert res.outputs == _want([3]) and res.timing_ms["queue"] < 500
    b = Batcher(_Fake(), max_windows=2, max_wait_s=30.0, name="t-full")
    b.start()
    try:
        res = b.submit([4, 5]).result(timeout=10)
    finally:
        b.stop()
    assert res.outputs == _want([4, 5]) and res.timing_ms["queue"] < 5000


@pytest.mark.parametrize("wait_s", [0.9, 10.0])
def test_a_job_arriving_within_max_wait_rides_in_the_same_batch(wait_s: float) -> None:
    """The worker, holding one job, waits up to ``max_wait_s`` for the next (then the batch is
    full and runs at once)."""
    fake = _Fake()
    b = Batcher(fake, max_windows=2, max_wait_s=wait_s, name=f"t-arrive-{wait_s}")
    b.start()
    try:
        fa = b.submit([1])
        deadline = time.perf_counter() + 10
        while b.depth and time.perf_counter() < deadline:  # the worker has taken it
            time.sleep(0.0002)
        fb = b.submit([2])
        assert fa.result(timeout=20).outputs == _want([1])
        assert fb.result(timeout=20).outputs == _want([2])
    finally:
        b.stop()
    assert fake.batches == [[1.0, 2.0]]


def test_a_job_cancelled_between_its_batches_is_dropped_and_the_worker_serves_on() -> None:
    """A 2-window job in batches of 1, cancelled while its first batch runs: its second window
    is skipped (an empty batch) and the worker goes on to the next job."""
    fake = _Fake()
    fake.gate = threading.Event()
    b = Batcher(fake, max_windows=1, max_wait_s=0.0, name="t-cancel-between")
    b.start()
    try:
        fa = b.submit([1, 2])
        assert fake.entered.wait(10)
        Batcher.cancel(fa)
        fake.gate.set()
        assert b.submit([3]).result(timeout=10).outputs == _want([3])
    finally:
        fake.gate.set()
        b.stop()
    assert fa.cancelled() and fake.batches == [[1.0], [3.0]]


def test_stop_waits_for_a_stuck_batch_only_its_timeout() -> None:
    fake = _Fake()
    fake.gate = threading.Event()
    b = Batcher(fake, name="t-stuck")
    b.start()
    release = threading.Timer(3.0, fake.gate.set)  # frees the worker should stop() hang
    release.start()
    try:
        fut = b.submit([1])
        assert fake.entered.wait(10)
        t0 = time.perf_counter()
        b.stop(timeout=0.05)
        assert time.perf_counter() - t0 < 1.5
    finally:
        fake.gate.set()
        release.cancel()
    assert fut.result(timeout=10).outputs == _want([1])  # the batch in hand still completes


def test_a_failed_batch_is_logged_with_its_size_and_traceback(caplog) -> None:
    fake = _Fake()
    fake.fail = True
    b = Batcher(fake, max_wait_s=0.0, name="t-log")
    b.start()
    try:
        with caplog.at_level(logging.ERROR, logger="app.batching"), b.paused():
            futs = [b.submit([1]), b.submit([2])]
        for f in futs:
            with pytest.raises(RuntimeError, match="forward exploded"):
                f.result(timeout=10)
    finally:
        b.stop()
    (rec,) = [r for r in caplog.records if r.name == "app.batching"]  # one batch, one line
    assert rec.getMessage() == "batch of 2 windows failed"
    assert rec.exc_info and str(rec.exc_info[1]) == "forward exploded"


def test_a_call_on_the_torch_thread_runs_there_directly(monkeypatch) -> None:
    """on_torch_thread from the torch thread itself calls directly (handing it to the
    one-thread pool from inside that pool would wait for itself forever)."""
    from app import batching

    pool = batching._TORCH_POOL

    class _Refuse:
        def submit(self, *a):
            raise AssertionError("handed to the pool from the torch thread")

    monkeypatch.setattr(batching, "_TORCH_POOL", _Refuse())
    name = pool.submit(on_torch_thread, lambda: threading.current_thread().name).result(10)
    assert name.startswith("torch")


def test_a_model_answering_fewer_outputs_than_windows_fails_the_job() -> None:
    """A decode that drops a window is a broken model: the job fails (not a result with a
    missing output), and the worker serves on."""
    fake = _Fake()
    fake.drop = True
    b = Batcher(fake, max_wait_s=0.0, name="t-drop")
    b.start()
    try:
        with pytest.raises(ValueError, match="zip"):
            b.submit([1, 2]).result(timeout=10)
        fake.drop = False
        assert b.submit([3]).result(timeout=10).outputs == _want([3])
    finally:
        b.stop()
