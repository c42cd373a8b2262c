"""loadtest/added_latency.py: the interleaved rounds, the summary and its table, and one short
real run against ``python -m app`` serving the synthetic models (a few calls: no timing is
asserted, only that every path answered and was counted)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import orjson
import pytest
from app_testlib import REPO

sys.path.insert(0, str(REPO / "loadtest"))

import added_latency as al  # noqa: E402
import payloads  # noqa: E402


@pytest.fixture(scope="module")
def pool(data_root: Path) -> tuple[np.ndarray, ...]:
    return payloads.real_windows(str(data_root))


def _times(ssp: dict[int, float], binary: dict[int, float], slstm: dict[int, float]) -> dict:
    return {al.SSP_JSON: {n: [v - 1, v, v + 1] for n, v in ssp.items()},
            al.SSP_BINARY: {n: [v, v, 99.0] for n, v in binary.items()},
            al.SLSTM_JSON: {n: [v] * 3 for n, v in slstm.items()}}


def test_summary_gives_p50_added_latency_and_ratio_per_path() -> None:
    s = al.summarise(_times({1: 30.0, 256: 34.0, 1024: 36.0}, {1: 28.0, 1024: 29.0},
                            {1: 20.0, 256: 40.0, 1024: 90.0}))
    ssp = s["paths"][al.SSP_JSON]
    assert ssp["p50_ms"] == {1: 30.0, 256: 34.0, 1024: 36.0}
    assert ssp["added_ms"] == pytest.approx(6.0) and ssp["ratio"] == pytest.approx(1.2)
    assert ssp["calls"] == 3 and ssp["agents"] == [1, 1024]
    assert s["paths"][al.SSP_BINARY]["added_ms"] == pytest.approx(1.0)  # median, not mean
    assert s["faster_than_slstm"] == [256, 1024]
    v = al.verdicts(s)
    assert v[0].startswith("SSP JSON: +6.0 ms") and v[0].endswith("target met")
    assert v[1].endswith("goal met")
    assert v[2].startswith("SSP JSON faster than Social-LSTM at [256, 1024]: met")


def test_targets_not_met_are_said_so() -> None:
    s = al.summarise(_times({1: 30.0, 1024: 45.0}, {1: 28.0, 1024: 33.0},
                            {1: 20.0, 256: 40.0, 1024: 30.0}))
    v = al.verdicts(s)
    assert v[0].endswith("NOT met") and v[1].endswith("NOT met")
    assert "NOT met" in v[2]


def test_markdown_has_a_row_per_path_in_order_and_every_count() -> None:
    md = al.markdown(al.summarise(_times({1: 30.0, 1024: 36.0}, {1: 28.0, 1024: 29.0},
                                         {1: 20.0, 1024: 90.0})))
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert rows[0] == "| path | p50 1 | p50 1024 | added | ratio | calls |"
    assert [r.split(" | ")[0] for r in rows[1:]] == [
        "| SSP JSON", "| SSP binary", "| Social-LSTM JSON"]
    assert rows[1] == "| SSP JSON | 30.0 | 36.0 | +6.0 | 1.20 | 3 |"
    assert "\n* SSP binary: +1.0 ms" in md


def test_rounds_are_shuffled_interleaved_and_warmup_is_not_counted(monkeypatch) -> None:
    reqs = [al.Request(p, n, "/", b"", {}) for p in (al.SSP_JSON, al.SSP_BINARY)
            for n in (1, 1024)]
    sent: list[tuple[str, int]] = []

    def fake_call(conn, req: al.Request) -> float:
        sent.append((req.path, req.agents))
        return float(len(sent))

    monkeypatch.setattr(al, "call", fake_call)
    times = al.measure("127.0.0.1", 9, reqs, calls=5, warmup=2)
    rounds = [sent[i:i + 4] for i in range(0, len(sent), 4)]
    assert len(rounds) == 7
    assert all(sorted(r) == sorted((q.path, q.agents) for q in reqs) for r in rounds)
    assert len({tuple(r) for r in rounds}) > 1  # the order changes between rounds
    assert all(len(v) == 5 for per_n in times.values() for v in per_n.values())
    assert min(min(v) for per_n in times.values() for v in per_n.values()) > 8  # after warm-up


def test_bodies_carry_the_same_agents_on_every_path(pool) -> None:
    reqs = al.build_requests("ssp-all", "slstm-all", [1, 64], pool)
    assert [(r.path, r.agents) for r in reqs] == [
        (p, n) for n in (1, 64) for p in (al.SSP_JSON, al.SSP_JSON_POS, al.SSP_BINARY,
                                          al.SSP_GRPC, al.SLSTM_JSON)]
    js, js_pos, binary, grpc_req, slstm = reqs[5:]
    pos = np.array([a["positions"] for a in orjson.loads(js.body)["scenes"][0]["agents"]])
    lean = orjson.loads(js_pos.body)
    assert lean.pop("outputs") == ["positions"] and lean == orjson.loads(js.body)
    hlen = int(binary.headers["Inference-Header-Content-Length"])
    tensor = np.frombuffer(binary.body[hlen:], "<f4").reshape(64, 8, 2)
    np.testing.assert_allclose(tensor, pos, atol=1e-5)
    from tritonclient.grpc import service_pb2 as pb

    msg = pb.ModelInferRequest.FromString(grpc_req.body)
    assert msg.model_name == "ssp-all" and list(msg.inputs[0].shape) == [64, 8, 2]
    np.testing.assert_array_equal(
        np.frombuffer(msg.raw_input_contents[0], "<f4").reshape(64, 8, 2), tensor)
    assert orjson.loads(slstm.body)["model"] == "slstm-all"
    assert binary.url == "/v2/models/ssp-all/infer"


def test_a_short_run_against_python_m_app(model_store: Path, pool, tmp_path: Path) -> None:
    """Three paths (a second synthetic model stands in for Social-LSTM), two counts, 2 calls."""
    s = al.run(model_store, "ssp-all", "ssp-lost", [1, 16], 2, 1, tmp_path / "svc.log", pool)
    assert set(s["paths"]) == {al.SSP_JSON, al.SSP_JSON_POS, al.SSP_BINARY, al.SSP_GRPC,
                               al.SLSTM_JSON}
    for p in s["paths"].values():
        assert p["calls"] == 2 and set(p["p50_ms"]) == {1, 16}
        assert all(v > 0 for v in p["p50_ms"].values())
    assert s["settings"]["slstm"] == "ssp-lost"
    assert "| SSP binary |" in "\n".join(al.markdown_section(s))


def test_a_missing_peer_is_skipped(model_store: Path, pool, tmp_path: Path) -> None:
    s = al.run(model_store, "ssp-all", "slstm-nowhere", [1, 4], 1, 0, tmp_path / "svc.log",
               pool)
    assert set(s["paths"]) == {al.SSP_JSON, al.SSP_JSON_POS, al.SSP_BINARY, al.SSP_GRPC}
    assert s["settings"]["slstm"] is None


def test_the_sweep_run_picks_the_models_by_kind_and_writes_its_json(
        model_store: Path, data_root: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("SSP_DATA", str(data_root))
    monkeypatch.setattr(al, "POINTS", (1, 4))
    manifests = {"ssp-lost": {"kind": "social-lstm"}, "ssp-all": {}}
    s = al.for_sweep(model_store, manifests, 1, tmp_path)
    assert s is not None and s["settings"]["ssp"] == "ssp-all"
    assert s["settings"]["slstm"] == "ssp-lost"
    assert orjson.loads((tmp_path / "added_latency.json").read_bytes())["settings"]["calls"] == 1
    assert al.for_sweep(model_store, manifests, 0, tmp_path) is None
    assert al.estimate_s(0) == 0 and al.estimate_s(40) > al.estimate_s(8) > 0


def test_the_sweep_stage_step_writes_both_paths_tables(model_store: Path, data_root: Path,
                                                      tmp_path: Path, monkeypatch) -> None:
    import stages

    monkeypatch.setenv("SSP_DATA", str(data_root))
    manifests = {"ssp-all": {"kind": "ssp"}}
    md = stages.stage_tables(model_store, manifests, 1, tmp_path)
    assert md is not None and md == (tmp_path / "stages.md").read_text()
    assert "| ssp-all | trained | json | 1024 |" in md
    assert "| ssp-all | trained | binary | 1024 |" in md
    assert "Forward batches of B windows" in md
    assert stages.stage_tables(model_store, manifests, 0, tmp_path) is None
    assert al.pick_models({"a": {"kind": "social-lstm"}, "b": {}}) == ("b", "a")
