"""ssp.training.budget.TimeBudget: the check `ssp train --max-minutes` makes before every step."""

from __future__ import annotations

from ssp.training.budget import TimeBudget


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_unlimited_never_stops() -> None:
    clock = Clock()
    b = TimeBudget(0, clock.t, clock)
    clock.t += 1e6
    assert not b.must_stop()


def test_keeps_back_one_step_and_the_validation() -> None:
    clock = Clock()
    b = TimeBudget(60.0, clock.t, clock)
    b.note_validation(10.0)  # epoch 0's validation took 10 s
    clock.t += 10.0
    for d in (2.0, 4.0):  # two steps, mean 3 s
        b.note_step(d)
    assert b.step_s == 3.0
    clock.t += 6.0
    assert b.elapsed_s() == 16.0
    assert not b.must_stop()  # 16 + 3 + 10 = 29 <= 60
    clock.t = 100.0 + 47.0
    assert not b.must_stop()  # 47 + 13 = 60: the last step and validation still fit
    clock.t += 0.5
    assert b.must_stop()  # 60.5 > 60: stop now, validate, end inside the budget


def test_resumed_run_counts_earlier_time() -> None:
    clock = Clock()
    b = TimeBudget(60.0, clock.t - 59.5, clock)  # resumed after 59.5 s of earlier training
    assert not b.must_stop()
    b.note_validation(1.0)
    assert b.must_stop()
