"""Load-test tooling: the request bodies (real agents, one window) and the sweep's result tables
(percentiles, ratio, throughput, Prometheus histogram quantiles) on synthetic data."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "loadtest"))

import payloads  # noqa: E402
import sweep  # noqa: E402

from app.schemas import PredictRequest  # noqa: E402
from ssp.core.geometry import RasterSpec  # noqa: E402
from ssp.core.tiling import plan_windows  # noqa: E402

COUNTS = (1, 4, 21, 64, 256, 1024)


@pytest.fixture(scope="module")
def pool(data_root: Path) -> tuple[np.ndarray, ...]:
    return payloads.real_windows(str(data_root))


@pytest.mark.parametrize("n", COUNTS)
def test_body_has_n_real_agents_in_one_window(n: int, pool: tuple[np.ndarray, ...]) -> None:
    body = payloads.request_body(n, model="ssp-all", windows=pool)
    req = PredictRequest.model_validate_json(payloads.encode(body))  # the service's own schema
    assert req.model == "ssp-all"
    agents = req.scenes[0].agents
    assert len(req.scenes) == 1 and len(agents) == n
    assert len({a.id for a in agents}) == n
    pos = np.array([a.positions for a in agents])  # [n, 8, 2]
    assert pos.shape == (n, 8, 2) and np.isfinite(pos).all()
    assert (pos.max((0, 1)) - pos.min((0, 1)) <= payloads.BOX_M).all()
    assert (np.abs(pos) <= payloads.BOX_M / 2).all()
    # the service's tiling (3 m margin) puts all of them in one 25.6 m window
    plan = plan_windows(pos[:, -1], RasterSpec(), 3.0, 64)
    assert len(plan.windows) == 1


def test_agents_are_real_tracks(pool: tuple[np.ndarray, ...]) -> None:
    """Every agent's displacements are those of a real ETH/UCY agent (tracks only moved)."""
    real = {tuple(np.round(np.diff(t, axis=0), 6).ravel()) for w in pool for t in w}
    agents = payloads.build_agents(256, windows=pool)
    for t in agents:
        assert tuple(np.round(np.diff(t, axis=0), 6).ravel()) in real


def test_small_counts_come_from_one_real_window(pool: tuple[np.ndarray, ...]) -> None:
    agents = payloads.build_agents(21, windows=pool)
    shifts = []
    for w in pool:
        if len(w) < 21:
            continue
        d = agents - w[:21]
        if np.allclose(d, d[0, 0], atol=1e-9):
            shifts.append(d[0, 0])
    assert shifts, "21 agents should be the first 21 of one real window, moved as a whole"


def test_builder_is_seeded_and_rejects_bad_counts(pool: tuple[np.ndarray, ...]) -> None:
    a = payloads.build_agents(300, seed=1, windows=pool)
    np.testing.assert_array_equal(a, payloads.build_agents(300, seed=1, windows=pool))
    assert not np.array_equal(a, payloads.build_agents(300, seed=2, windows=pool))
    with pytest.raises(ValueError):
        payloads.build_agents(0, windows=pool)


# --- sweep results ------------------------------------------------------------------------------

def _write_raw(path: Path, rows: list[tuple[float, str, float, int]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["start_s", "name", "ms", "ok", "bytes"])
        for r in rows:
            w.writerow([*r, 100])


def test_latency_table_and_ratio_on_a_synthetic_csv(tmp_path: Path) -> None:
    rows: list[tuple[float, str, float, int]] = []
    t = 0.0
    for n, base in ((1, 100.0), (1024, 110.0)):
        rows += [(t + k, f"/predict [agents={n}] warmup", 5000.0, 1) for k in range(3)]
        for k in range(1, 101):  # 1..100 ms above base
            rows.append((t + k * 0.2, f"/predict [agents={n}]", base + k, 1))
        rows.append((t + 30.0, f"/predict [agents={n}]", 1.0, 0))  # a failure: not a latency
        t += 100.0
    _write_raw(tmp_path / "raw.csv", rows)
    tab = sweep.latency_table(sweep.read_raw(tmp_path / "raw.csv"))
    assert sorted(tab) == [1, 1024]
    s1, s2 = tab[1], tab[1024]
    assert (s1.requests, s1.failures) == (101, 1)
    ms = np.arange(1, 101) + 100.0
    assert s1.p50 == pytest.approx(np.percentile(ms, 50))
    assert s1.p95 == pytest.approx(np.percentile(ms, 95))
    assert s1.p99 == pytest.approx(np.percentile(ms, 99))
    assert s1.mean == pytest.approx(150.5)
    assert s2.p50 == pytest.approx(160.5)
    assert sweep.p50_ratio(tab) == pytest.approx(160.5 / 150.5)
    md = sweep.markdown_latency({"ssp-all": tab})
    assert "| ssp-all | 1024 | 101 | 1 | 160.5 |" in md
    assert "| ssp-all | 150.5 (1) | 160.5 (1024) | 1.066 |" in sweep.markdown_ratios(
        {"ssp-all": tab})


def test_throughput_counts_scenes_over_the_span(tmp_path: Path) -> None:
    rows = [(0.0, "/predict [agents=21] warmup", 500.0, 1)]
    rows += [(1.0 + k, "/predict [agents=21]", 1000.0, 1) for k in range(10)]  # ends at 11 s
    rows.append((5.0, "/predict [agents=21]", 3.0, 0))
    _write_raw(tmp_path / "sat.csv", rows)
    r = sweep.throughput(sweep.read_raw(tmp_path / "sat.csv"))
    assert r["requests"] == 10 and r["failures"] == 1
    assert r["scenes_per_s"] == pytest.approx(1.0)
    assert r["p50_ms"] == pytest.approx(1000.0)


def test_histogram_quantiles_from_prometheus_text() -> None:
    def text(c: tuple[int, int, int, int]) -> str:
        les = ("0.01", "0.1", "1.0", "+Inf")
        return "\n".join(
            [f'ssp_request_duration_seconds_bucket{{agents="9-32",le="{le}"}} {v}.0'
             for le, v in zip(les, c, strict=True)]
            + ['ssp_request_duration_seconds_count{agents="9-32"} 1.0', "other_metric 3"])

    before = sweep.parse_histogram(text((0, 0, 0, 0)))
    after = sweep.parse_histogram(text((10, 30, 40, 40)))
    d = sweep.histogram_delta(before, after)["9-32"]
    assert d == {0.01: 10.0, 0.1: 30.0, 1.0: 40.0, float("inf"): 40.0}
    # rank 20 of 40 falls halfway through the (0.01, 0.1] bucket
    assert sweep.histogram_quantile(0.5, d) == pytest.approx(0.055)
    assert sweep.histogram_quantile(0.25, d) == pytest.approx(0.01)
    assert np.isnan(sweep.histogram_quantile(0.5, {1.0: 0.0, float("inf"): 0.0}))
    assert sweep.band_of(21) == "9-32" and sweep.band_of(1024) == "513+"


def test_update_docs_replaces_only_the_marked_block(tmp_path: Path) -> None:
    doc = tmp_path / "perf.md"
    doc.write_text(f"# Perf\n\nintro\n{sweep.BEGIN}\nold\n{sweep.END}\n\nafter\n")
    sweep.update_docs(doc, "| new | table |\n")
    assert doc.read_text() == (f"# Perf\n\nintro\n{sweep.BEGIN}\n| new | table |\n{sweep.END}"
                               "\n\nafter\n")
    (tmp_path / "bare.md").write_text("no markers")
    with pytest.raises(ValueError):
        sweep.update_docs(tmp_path / "bare.md", "x")


def test_point_names_match_the_sweep_parser() -> None:
    """The names the locustfile gives its requests are the ones the sweep's parser splits by
    point and leaves out as warm-up. The locustfile runs in a child process (importing locust
    monkey-patches the standard library of the process that imports it)."""
    code = ("import json, sys; sys.path.insert(0, 'loadtest'); import locustfile as lf; "
            "print(json.dumps([[n, w, lf.point_name(n, w)] for n in (1, 21, 1024) "
            "for w in (False, True)]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         timeout=120, env={**os.environ, "LOADTEST_POINTS": ""}, check=True)
    names = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(names) == 6
    for n, warm, name in names:
        m = sweep.NAME_RE.match(name)
        assert m is not None, name
        assert int(m.group(1)) == n and bool(m.group(2)) == warm
    # the tables keep only the measured requests of each point
    rows = [{"name": name, "ms": 1.0, "ok": 1, "start_s": 0.0, "bytes": 1} for *_, name in names]
    tab = sweep.latency_table(rows)
    assert sorted(tab) == [1, 21, 1024] and all(t.requests == 1 for t in tab.values())
    assert sweep.NAME_RE.match("/predict [agents=21]").groups() == ("21", None)
    assert sweep.NAME_RE.match("/predict [agents=21] warmup").group(2) == " warmup"
    assert sweep.NAME_RE.match("/predict") is None


def test_throughput_p95_and_prometheus_columns(tmp_path: Path) -> None:
    rows = [(1.0 + k, "/predict [agents=21]", 100.0 + 10 * k, 1) for k in range(21)]
    _write_raw(tmp_path / "sat.csv", rows)
    r = sweep.throughput(sweep.read_raw(tmp_path / "sat.csv"))
    assert r["p50_ms"] == pytest.approx(200.0) and r["p95_ms"] == pytest.approx(290.0)
    plain = sweep.markdown_throughput({"m": {"on": dict(r)}}, 8, 21)
    assert "Prometheus" not in plain and plain.endswith("| 200.0 | 290.0 |")
    r.update(prometheus_p50_ms=190.0, prometheus_p95_ms=300.0)
    md = sweep.markdown_throughput({"m": {"on": r}}, 8, 21)
    assert "p95 ms (Prometheus) |" in md and md.endswith("| 200.0 | 290.0 | 190.0 | 300.0 |")


def test_a_saturation_run_with_workers_adds_one_start_and_a_run_per_model() -> None:
    base = sweep.estimate_s(2, 5, 20.0, 30.0, True)
    assert base == pytest.approx(2 * 5 * 20.0 + 2 * 2 * 30.0 + 2 * sweep.STARTUP_S
                                 + 6 * sweep.RUN_OVERHEAD_S)
    more = sweep.estimate_s(2, 5, 20.0, 30.0, True, sat_workers=2)
    assert more - base == pytest.approx(2 * 30.0 + sweep.STARTUP_S + 2 * sweep.RUN_OVERHEAD_S)
    assert sweep.estimate_s(2, 5, 20.0, 30.0, True, sat_workers=1) == base
    none = sweep.estimate_s(2, 5, 20.0, 30.0, False)
    assert sweep.estimate_s(2, 5, 20.0, 30.0, False, sat_workers=2) == none
    r = {"scenes_per_s": 81.234, "requests": 1600, "failures": 0, "p50_ms": 95.0, "p95_ms": 140.0}
    md = sweep.markdown_throughput({"m": {"on": dict(r), "on, 2 workers": dict(r)}}, 8, 21)
    assert md.splitlines()[-1] == "| m | on, 2 workers | 81.23 | 1600 | 0 | 95.0 | 140.0 |"
