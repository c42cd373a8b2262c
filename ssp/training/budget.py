"""A training run's wall-clock budget (``ssp train --max-minutes``), checked before every step.

The budget covers everything the run does after it started: the validations (the untrained
epoch 0 and one after each epoch) as well as the training steps. Before each step the trainer
asks :meth:`TimeBudget.must_stop`, which keeps back the time of one more step and of the
validation that must follow it (both estimated from the run's own measurements), so a run ends
with its last validation inside the budget instead of overrunning it by a whole epoch.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class TimeBudget:
    """Seconds allowed since ``t_start`` (0 = unlimited), and running estimates of the cost of
    one training step and of one validation (seconds)."""

    def __init__(self, limit_s: float, t_start: float,
                 clock: Callable[[], float] = time.time) -> None:
        self.limit_s = float(limit_s)
        self.t_start = t_start
        self.clock = clock
        self.step_s = 0.0  # mean duration of a training step so far
        self.val_s = 0.0  # duration of the latest validation
        self._steps = 0

    def elapsed_s(self) -> float:
        """Seconds since the run started (a resumed run includes its earlier time)."""
        return self.clock() - self.t_start

    def note_step(self, seconds: float) -> None:
        """Record one training step's duration (s)."""
        self._steps += 1
        self.step_s += (seconds - self.step_s) / self._steps

    def note_validation(self, seconds: float) -> None:
        """Record a validation's duration (s)."""
        self.val_s = seconds

    def must_stop(self) -> bool:
        """True when one more step plus the validation after it would end past the limit."""
        if self.limit_s <= 0:
            return False
        return self.elapsed_s() + self.step_s + self.val_s > self.limit_s
