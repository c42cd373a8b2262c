"""The stage benchmark as a step of the load test (``loadtest/sweep.py``): ``bench/bench_stages.py``
at 1 and 1024 agents, both request paths, in a process of its own once the service is stopped, its
tables for the report."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path
from typing import Any

from added_latency import pick_models

log = logging.getLogger("loadtest.stages")

REPO = Path(__file__).resolve().parent.parent
ESTIMATE_S = 90.0  # time estimate of the stage benchmark (s)


def stage_tables(store: Path, manifests: dict[str, dict[str, Any]], repeats: int, out: Path
                 ) -> str | None:
    """``bench/bench_stages.py`` at 1 and 1024 agents for the first SSP model and the first
    Social-LSTM of the sweep (``kind`` in their manifests), in a process of its own; its tables
    (also ``out/stages.md``, its output ``out/stages.log``), or None when ``repeats`` is 0, no
    SSP model is measured or the benchmark fails (logged). The forward runs with the torch
    threads of the service's settings (``SSP_TORCH_THREADS``, default 1)."""
    ssp, slstm = pick_models(manifests)
    if repeats <= 0 or ssp is None:
        return None
    from app.settings import Settings  # the torch threads of the service the sweep starts

    cmd = [sys.executable, str(REPO / "bench" / "bench_stages.py"), "--model", str(store / ssp),
           "--agents", "1,1024", "--batches", "1,16", "--repeats", str(repeats),
           "--threads", str(Settings().torch_threads), "--markdown", str(out / "stages.md")]
    if slstm:
        cmd += ["--slstm", str(store / slstm)]
    with open(out / "stages.log", "w") as logf:
        rc = subprocess.run(cmd, cwd=REPO, stdout=logf, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        log.error("bench_stages.py failed (%d); see %s", rc, out / "stages.log")
        return None
    return (out / "stages.md").read_text()
