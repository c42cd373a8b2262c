"""bench/bench_tracing.py runs and reports the three cases (a smoke run, no timing asserted)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_tracing_benchmark_reports_every_case() -> None:
    out = subprocess.run([sys.executable, "bench/bench_tracing.py", "--calls", "50",
                          "--rounds", "1"], cwd=REPO, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    for case in ("bare app", "request id, no tracer", "request id + span"):
        assert case in out
    assert "added without an endpoint:" in out
