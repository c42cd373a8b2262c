"""Dynamic batching: one worker thread per model coalesces queued requests into forward batches.

As Triton's dynamic batcher: the worker takes the oldest queued job, then keeps taking jobs that
are already queued or arrive within ``max_wait_s`` until the batch holds ``max_windows`` windows,
and runs rasterise -> forward -> decode once for all of them. A job bigger than ``max_windows``
is split over consecutive batches. The queue is bounded: :meth:`Batcher.submit` raises
:class:`QueueFull` (the route answers 503 with Retry-After) instead of letting latency grow.

Timing reported per job (milliseconds):

* ``queue``: submit -> the start of the first batch that carries one of its windows;
* ``rasterise``, ``forward``, ``decode``: summed over the batches that carried its windows (the
  time the request waited for each stage, shared with the other requests of the batch);
* per group (scene): ``rasterise`` and ``decode`` of that scene's own windows, ``forward`` of
  the batch(es) it rode in.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

from app import metrics
from ssp.contracts.predictor import StagedPredictor, WindowInput, WindowOutput

log = logging.getLogger(__name__)


T = TypeVar("T")

# -- the service's one torch thread -----------------------------------------------------------
# torch's CPU kernels run on an OpenMP thread team per calling thread. While more than one
# thread that has used torch is alive, the teams together hold more threads than this machine
# has cores, libgomp then stops spin-waiting between parallel regions, and each of the
# forward's many small regions pays a futex wake-up: `bench/bench_threads.py` times ssp-all's
# forward at 29-34 ms alone and 83-86 ms beside an idle thread that has used torch (as the model
# loader's was, or another model's batch worker). So every torch call of the service -
# loading, warm-up and all models' batches - runs on this one thread.
_torch_local = threading.local()
_TORCH_POOL = cf.ThreadPoolExecutor(
    max_workers=1, thread_name_prefix="torch",
    initializer=lambda: setattr(_torch_local, "is_torch_thread", True))


def on_torch_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` run on the service's torch thread (directly when already on it); blocks
    until it returns and re-raises what it raised."""
    if getattr(_torch_local, "is_torch_thread", False):
        return fn(*args)
    return _TORCH_POOL.submit(fn, *args).result()


class QueueFull(RuntimeError):
    """The model's request queue is full."""


@dataclass
class JobResult:
    """What a job gets back: one output per submitted window, and timings (ms)."""

    outputs: list[WindowOutput]
    timing_ms: dict[str, float]
    group_timing_ms: dict[int, dict[str, float]]
    batch_windows: list[int] = field(default_factory=list)  # the size of each batch it rode
    t_submit: float = 0.0  # time.perf_counter() at submit


@dataclass
class _Job:
    items: list[WindowInput]
    groups: list[int]
    future: cf.Future
    t_submit: float
    outputs: list[WindowOutput | None] = field(default_factory=list)
    remaining: int = 0
    t_first_batch: float | None = None
    timing: dict[str, float] = field(
        default_factory=lambda: {"rasterise": 0.0, "forward": 0.0, "decode": 0.0})
    group_timing: dict[int, dict[str, float]] = field(default_factory=dict)
    batch_windows: list[int] = field(default_factory=list)


class Batcher:
    """Bounded queue + worker thread running one model's forward batches.

    Args:
        predictor: the loaded model.
        max_windows: windows per forward pass.
        max_wait_s: how long to wait for more jobs after the first one is taken.
        queue_size: jobs that may wait; more raise :class:`QueueFull`.
        coalesce: False runs one job per batch (dynamic batching off).
        name: model name (thread name, metric label).

    The worker thread only queues and coalesces; each batch's stages run on the service's one
    torch thread (:func:`on_torch_thread`).
    """

    def __init__(self, predictor: StagedPredictor, max_windows: int = 16,
                 max_wait_s: float = 0.002, queue_size: int = 64, coalesce: bool = True,
                 name: str = "model") -> None:
        self.predictor = predictor
        self.max_windows = max(1, int(max_windows))
        self.max_wait_s = max(0.0, float(max_wait_s))
        self.coalesce = coalesce
        self.name = name
        self.queue_size = max(1, int(queue_size))
        self._jobs: deque[_Job] = deque()  # guarded by _cv
        self._cv = threading.Condition()
        self._paused = False
        self._stop = False
        self._pending: deque[tuple[_Job, int]] = deque()  # worker thread only
        self._thread: threading.Thread | None = None
        self._depth = metrics.QUEUE_DEPTH.labels(model=name)
        metrics.QUEUE_CAPACITY.labels(model=name).set(self.queue_size)

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name=f"batcher-{self.name}",
                                            daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker; jobs still queued fail with RuntimeError."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self._cv:
            jobs, self._jobs = list(self._jobs), deque()
        for job in jobs:
            if not job.future.done():
                job.future.set_exception(RuntimeError("service is shutting down"))

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Hold the worker (it finishes the batch in hand, then takes no new job) while inside;
        used to drain for maintenance and by tests to fill the queue deterministically."""
        with self._cv:
            self._paused = True
        try:
            yield
        finally:
            with self._cv:
                self._paused = False
                self._cv.notify_all()

    @property
    def depth(self) -> int:
        """Jobs waiting in the queue."""
        with self._cv:
            return len(self._jobs)

    @property
    def full(self) -> bool:
        """True when :meth:`submit` would raise :class:`QueueFull` now."""
        with self._cv:
            return len(self._jobs) >= self.queue_size

    # -- submission --------------------------------------------------------------------------

    def submit(self, items: Sequence[WindowInput], groups: Sequence[int] | None = None
               ) -> cf.Future:
        """Queue windows for prediction; the future resolves to a :class:`JobResult`.

        Args:
            items: the job's windows.
            groups: per window, a group id (the scene index) for per-group timing.

        Raises:
            QueueFull: the queue holds ``queue_size`` jobs already.
        """
        items = list(items)
        groups = list(groups) if groups is not None else [0] * len(items)
        fut: cf.Future = cf.Future()
        job = _Job(items, groups, fut, time.perf_counter(), [None] * len(items), len(items))
        for g in set(groups):
            job.group_timing[g] = {"rasterise": 0.0, "forward": 0.0, "decode": 0.0}
        if not items:
            fut.set_result(JobResult([], {"queue": 0.0, **job.timing}, job.group_timing,
                                     t_submit=job.t_submit))
            return fut
        with self._cv:
            if len(self._jobs) >= self.queue_size:
                raise QueueFull(f"model {self.name!r}: {self.queue_size} requests queued")
            self._jobs.append(job)
            depth = len(self._jobs)
            self._cv.notify()
        self._depth.set(depth)
        return fut

    @staticmethod
    def cancel(fut: cf.Future) -> None:
        """Abandon the job behind ``fut`` (its windows not yet run are skipped)."""
        fut.cancel()

    # -- worker ------------------------------------------------------------------------------

    def _take(self, timeout: float | None) -> bool:
        """Move the oldest queued job to the pending windows; wait up to ``timeout`` seconds
        for one (None = until stopped). False when none came (or paused, or stopping)."""
        deadline = None if timeout is None else time.perf_counter() + timeout
        with self._cv:
            while not self._stop and (self._paused or not self._jobs):
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
            if self._stop:
                return False
            job = self._jobs.popleft()
            depth = len(self._jobs)
        self._depth.set(depth)
        if not job.future.done():  # abandoned jobs are dropped
            self._pending.extend((job, i) for i in range(len(job.items)))
        return True

    def _collect(self) -> list[tuple[_Job, int]]:
        """Wait for work and return up to ``max_windows`` (job, window index) pairs."""
        while not self._pending:
            if not self._take(None):
                return []
        if self.coalesce:
            deadline = time.perf_counter() + self.max_wait_s
            while len(self._pending) < self.max_windows:
                if not self._take(max(0.0, deadline - time.perf_counter())):
                    break
        batch: list[tuple[_Job, int]] = []
        first_job = self._pending[0][0]
        while self._pending and len(batch) < self.max_windows:
            job, i = self._pending[0]
            if not self.coalesce and job is not first_job:
                break
            self._pending.popleft()
            if not job.future.done():
                batch.append((job, i))
        return batch

    def _loop(self) -> None:
        while True:
            batch = self._collect()
            if not batch:
                if self._stop:
                    return
                continue
            try:
                on_torch_thread(self._run, batch)  # the stages, on the one torch thread
            except Exception as e:  # a bug or a broken model: fail the jobs, keep serving
                log.exception("batch of %d windows failed", len(batch))
                for job in {id(j): j for j, _ in batch}.values():
                    if not job.future.done():
                        job.future.set_exception(e)

    def _run(self, batch: list[tuple[_Job, int]]) -> None:
        pred = self.predictor
        t_start = time.perf_counter()
        jobs = list({id(j): j for j, _ in batch}.values())
        for job in jobs:
            if job.t_first_batch is None:
                job.t_first_batch = t_start
            job.batch_windows.append(len(batch))
        # Segments: consecutive windows of the same (job, group).
        segments: list[tuple[_Job, int, list[int]]] = []
        for job, i in batch:
            g = job.groups[i]
            if segments and segments[-1][0] is job and segments[-1][1] == g:
                segments[-1][2].append(i)
            else:
                segments.append((job, g, [i]))
        # rasterise per segment (exact per-scene time), then one forward for the batch.
        tensors = []
        seg_ms: list[dict[str, float]] = []
        for job, _, idx in segments:
            t0 = time.perf_counter()
            tensors.append(pred.rasterise([job.items[i] for i in idx]))
            seg_ms.append({"rasterise": (time.perf_counter() - t0) * 1e3})
        inputs = pred.collate(tensors)  # the predictor joins its own tensors
        t1 = time.perf_counter()
        outputs = pred.forward(*inputs)
        t2 = time.perf_counter()
        off = 0
        for (job, _, idx), ms in zip(segments, seg_ms, strict=True):
            t0 = time.perf_counter()
            outs = pred.decode([job.items[i] for i in idx],
                               *pred.split(outputs, off, off + len(idx)))
            ms["decode"] = (time.perf_counter() - t0) * 1e3
            off += len(idx)
            for i, o in zip(idx, outs, strict=True):
                job.outputs[i] = o
        t3 = time.perf_counter()
        stage = {"rasterise": (t1 - t_start) * 1e3, "forward": (t2 - t1) * 1e3,
                 "decode": (t3 - t2) * 1e3}
        metrics.BATCH_WINDOWS.observe(len(batch))
        metrics.BATCH_SCENES.observe(len({(id(j), g) for j, g, _ in segments}))
        for job in jobs:
            for k, v in stage.items():
                job.timing[k] += v
        for (job, g, _), ms in zip(segments, seg_ms, strict=True):
            gt = job.group_timing[g]
            gt["rasterise"] += ms["rasterise"]
            gt["decode"] += ms["decode"]
        for job in jobs:
            for g in {job.groups[i] for j, i in batch if j is job}:
                job.group_timing[g]["forward"] += stage["forward"]
            job.remaining -= sum(1 for j, _ in batch if j is job)
            if job.remaining == 0 and not job.future.done():
                queue_ms = ((job.t_first_batch or t_start) - job.t_submit) * 1e3
                job.future.set_result(JobResult(
                    list(job.outputs), {"queue": queue_ms, **job.timing}, job.group_timing,
                    list(job.batch_windows), job.t_submit))

