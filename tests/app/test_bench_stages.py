"""bench/bench_stages.py runs both request paths through every stage (one repeat, the synthetic
model: the numbers are not looked at, only that each stage is there and timed)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from app_testlib import REPO

sys.path.insert(0, str(REPO / "bench"))

import bench_stages  # noqa: E402


def test_each_stage_of_both_paths_at_1_and_16_agents(model_store: Path, data_root: Path,
                                                     capsys, monkeypatch) -> None:
    monkeypatch.setenv("SSP_DATA", str(data_root))
    assert bench_stages.main(["--model", str(model_store / "ssp-all"), "--agents", "1,16",
                              "--batches", "1", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    rows = [json.loads(line) for line in out.splitlines()
            if line.startswith("{") and '"path"' in line]
    assert sorted((r["path"], r["agents"]) for r in rows) == [
        ("binary", 1), ("binary", 16), ("json", 1), ("json", 16)]
    assert bench_stages.STAGES == ("parse", "plan", "rasterise", "forward", "decode", "merge",
                                   "serialise")
    for r in rows:
        assert all(r[s] >= 0 for s in bench_stages.STAGES)
        assert abs(r["total"] - sum(r[s] for s in bench_stages.STAGES)) < 1e-9
        assert (r["parse_pydantic"] is None) == (r["path"] == "binary")
    assert "| ssp-all | trained | binary | 16 |" in out
