"""The mixed-traffic load test (loadtest/mixed_run.py): its request pool, its tables and
verdicts on synthetic records, and one short real run against the service."""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "loadtest"))

import mixed_pool  # noqa: E402
import mixed_run  # noqa: E402
import payloads  # noqa: E402

from app.schemas import PredictRequest  # noqa: E402


@pytest.fixture(scope="module")
def windows(data_root: Path) -> tuple[np.ndarray, ...]:
    return payloads.real_windows(str(data_root))


def test_log_uniform_counts_cover_the_range_evenly_in_log() -> None:
    rng = random.Random(0)
    counts = np.array([mixed_pool.log_uniform(rng, 1024) for _ in range(20000)])
    assert counts.min() == 1 and counts.max() <= 1024
    decades = np.histogram(np.log10(counts), bins=[0, 1, 2, 3.01])[0] / len(counts)
    # log-uniform over 1..1025: about a third per decade (the first gets the rounding)
    assert np.allclose(decades, [0.33, 0.33, 0.33], atol=0.04), decades


def test_the_pool_mixes_scenes_crowds_protocols_and_models(windows) -> None:
    from tritonclient.grpc import service_pb2 as pb

    pool = mixed_pool.build_pool(120, ["ssp-all", "slstm-all"], ["ssp-all"], (0.125, 0.125),
                                 300, seed=1, windows=windows)
    assert len(pool) == 120
    binary = [r for r in pool if r.kind == "binary"]
    grpc = [r for r in pool if r.kind == "grpc"]
    assert 6 <= len(binary) <= 26 and 6 <= len(grpc) <= 26  # about an eighth each
    assert all(r.model == "ssp-all" and r.scenes == 1 and "/v2/models/" in r.url
               for r in binary)
    for r in binary:
        hlen = int(r.headers["Inference-Header-Content-Length"])
        head = json.loads(r.body[:hlen])
        assert head["inputs"][0]["shape"] == [r.agents, 8, 2]
    for r in grpc:
        msg = pb.ModelInferRequest.FromString(r.body)
        assert msg.model_name == r.model == r.url == "ssp-all" and r.scenes == 1
        assert list(msg.inputs[0].shape) == [r.agents, 8, 2]
        assert len(msg.raw_input_contents[0]) == r.agents * 8 * 2 * 4
    for r in pool:
        if r.kind != "json":
            continue
        req = PredictRequest.model_validate_json(r.body)  # the service's own schema
        assert req.model == r.model and len(req.scenes) == r.scenes
        assert sum(len(s.agents) for s in req.scenes) == r.agents
        assert all(1 <= len(s.agents) <= 300 for s in req.scenes)
    json_pool = [r for r in pool if r.kind == "json"]
    assert {r.scenes for r in json_pool} == {1, 2, 3, 4}
    assert {r.model for r in json_pool} == {"ssp-all", "slstm-all"}
    again = mixed_pool.build_pool(120, ["ssp-all", "slstm-all"], ["ssp-all"], (0.125, 0.125),
                                  300, seed=1, windows=windows)
    assert [r.body for r in again] == [r.body for r in pool]  # seeded


def _req(agents: int) -> mixed_pool.MixedRequest:
    return mixed_pool.MixedRequest("json", "m", agents, 1, "/predict", b"", {})


def test_band_table_and_verdict_on_synthetic_records() -> None:
    pool = [_req(1), _req(5), _req(900)]
    recs = [mixed_run.Record(0.0, 0, 10.0 + k, 200, False, 0) for k in range(100)]
    recs += [mixed_run.Record(0.0, 2, 100.0, 200, False, 1),
             mixed_run.Record(0.0, 1, 30.0, 503, True, 2)]
    table = mixed_run.band_table(recs, pool)
    # in band order; no 200 in the band of 5 agents: not listed
    assert list(table) == ["1", mixed_run.sweep.band_of(900), "all"]
    assert table["1"]["count"] == 100 and table["1"]["p50"] == pytest.approx(59.5)
    assert table["1"]["p99"] == pytest.approx(108.01)
    cmp_ok = {"compared": 1, "max_difference_m": 0.0, "mismatches": []}
    v = mixed_run.verdict(recs, cmp_ok)
    assert (v["requests"], v["ok"], v["shed_503"], v["errors"], v["passed"]) == (
        102, 101, 1, 0, True)
    v = mixed_run.verdict(recs + [mixed_run.Record(0.0, 0, 1.0, 500, False, 0)], cmp_ok)
    assert v["errors"] == 1 and not v["passed"]
    v = mixed_run.verdict(recs + [mixed_run.Record(0.0, 1, 1.0, 503, False, 0)], cmp_ok)
    assert v["errors"] == 1 and not v["passed"]  # a 503 without Retry-After is an error
    assert not mixed_run.verdict(recs, {**cmp_ok, "mismatches": ["x"]})["passed"]
    shed = [mixed_run.Record(0.0, 1, 1.0, 503, True, 0)] * 10
    assert not mixed_run.verdict(recs[:50] + shed, cmp_ok)["passed"]  # 50 of 60 answered


def test_rss_growth_compares_the_first_and_last_minute_after_warmup() -> None:
    samples = [(t, 100_000_000 if t < 60 else (200_000_000 if t < 120 else 210_000_000))
               for t in range(0, 600, 5)]
    g = mixed_run.rss_growth(samples, warmup_s=60)
    assert g["first_mb"] == 200 and g["last_mb"] == 210 and g["peak_mb"] == 210
    assert g["growth"] == pytest.approx(0.05)
    assert mixed_run.rss_growth([(0, 1)], warmup_s=60) == {}


def test_a_short_real_run_answers_everything_and_matches_alone(tmp_path, data_root) -> None:
    """Two users for a few seconds against the shipped ssp-all and slstm-all."""
    out = tmp_path / "run"
    code = mixed_run.main(["--models", "ssp-all,slstm-all", "--users", "2", "--duration-s", "4",
                           "--warmup-s", "0", "--pool", "12", "--max-agents", "64",
                           "--binary-share", "0.3", "--grpc-share", "0.3",
                           "--samples", "12", "--no-docs", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    v, c = summary["verdict"], summary["comparison"]
    assert code == 0, summary
    assert v["requests"] > 0 and v["errors"] == 0 and v["passed"]
    assert c["compared"] >= 1 and c["mismatches"] == [] and c["max_difference_m"] <= 1e-4
    rows = (out / "requests.csv").read_text().splitlines()
    assert len(rows) - 1 == v["requests"]
    kinds = {row.split(",")[2] for row in rows[1:]}
    assert kinds == {"json", "binary", "grpc"}, kinds  # every protocol answered 200
    assert "errors" in (out / "summary.md").read_text()


def test_grpc_statuses_counted_as_the_service_maps_them() -> None:
    from app.grpc_front.servicer import CODES

    for status, code in CODES.items():  # every code the service sends is counted, not as 500
        counted = mixed_pool.GRPC_AS_HTTP[code.name]
        assert counted == status or (code.name == "RESOURCE_EXHAUSTED" and counted == 503)
