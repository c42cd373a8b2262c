"""bench/bench_contention.py runs end to end (3 passes per case on a synthetic model, idle and
beside one busy process): a smoke check of the code path, no timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO / "bench"))

import bench_contention  # noqa: E402
from app_testlib import DRIFT_CELLS, SyntheticSSP, write_model  # noqa: E402


def test_quick_run_writes_every_case(tmp_path: Path) -> None:
    model = write_model(tmp_path, "ssp-all", SyntheticSSP(DRIFT_CELLS))
    out = tmp_path / "c.json"
    r = subprocess.run([sys.executable, str(REPO / "bench" / "bench_contention.py"), "--quick",
                        "--model", str(model), "--threads", "1", "--wait-policies",
                        "PASSIVE", "--workers", "1", "--busy", "0,1", "--json",
                        str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = json.loads(out.read_text())["rows"]
    cases = [(x["wait_policy"], x["busy"]) for x in rows]
    assert cases == [("PASSIVE", 0), ("PASSIVE", 1)]
    assert all(x["passes"] == 3 and 0 < x["median_ms"] <= x["max_ms"] for x in rows)
    assert "| 1 | PASSIVE | 1 | 1 | 3 |" in r.stdout


def test_markdown_gives_the_busy_over_idle_ratio() -> None:
    rows = [{"threads": 2, "wait_policy": "default", "workers": 1, "busy": b, "passes": 5,
             "median_ms": m, "p90_ms": m, "max_ms": m} for b, m in ((0, 30.0), (1, 3000.0))]
    md = bench_contention.markdown(rows)
    assert md.splitlines()[-1].endswith("| 100.00 |")
    assert md.splitlines()[-2].endswith("|  |")
