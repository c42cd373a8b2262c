"""Evaluation: the README reference table, the oracle ceiling, the model path and `ssp eval`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ssp.cli import main
from ssp.core.geometry import RasterSpec
from ssp.data.ethucy import SPLITS
from ssp.data.windows import windows_for_split
from ssp.evaluation.benchmark import (
    MethodOutput,
    cv_method,
    evaluate,
    evaluate_windows,
    linear_method,
)
from ssp.models.ssp.oracle import OracleMethod

# The README's reference table: (ADE, FDE) in metres.
README_CV = {"eth": (0.995, 2.234), "hotel": (0.323, 0.617), "univ": (0.524, 1.165),
             "zara1": (0.431, 0.960), "zara2": (0.326, 0.728), "average": (0.520, 1.141)}
README_LINEAR = {"eth": (1.021, 2.184), "hotel": (0.256, 0.468), "univ": (0.737, 1.429),
                 "zara1": (0.609, 1.192), "zara2": (0.458, 0.896), "average": (0.616, 1.234)}
KEYS = {"ade", "fde", "ade_norm", "fde_norm", "windows", "agents"}


@pytest.mark.parametrize(("method", "table"), [(cv_method, README_CV),
                                               (linear_method, README_LINEAR)])
def test_baselines_reproduce_readme_table(method, table, data_root: Path) -> None:
    res = evaluate(method, SPLITS, data_root)
    assert set(res) == {*SPLITS, "average"}
    for split, (ade, fde) in table.items():
        assert round(res[split]["ade"], 3) == pytest.approx(ade, abs=1e-9), split
        assert round(res[split]["fde"], 3) == pytest.approx(fde, abs=1e-9), split
    extent = RasterSpec().extent_m
    for split in SPLITS:
        assert res[split]["ade_norm"] == pytest.approx(res[split]["ade"] / extent)
        assert res[split]["fde_norm"] == pytest.approx(res[split]["fde"] / 25.6)
    assert res["average"]["agents"] == 181 + 1053 + 24334 + 2253 + 5833


def test_ground_truth_scores_zero_and_bad_shapes_fail(data_root: Path) -> None:
    ws = windows_for_split("hotel", "test", data_root)[:30]
    res = evaluate_windows(lambda w: [x.fut.copy() for x in w], ws)
    assert res["ade"] == 0.0 and res["fde"] == 0.0
    assert res["agents"] == sum(w.n_eval for w in ws) and res["windows"] == 30
    with pytest.raises(ValueError):
        evaluate_windows(lambda w: [x.fut[:, :11] for x in w], ws)
    with pytest.raises(ValueError):
        evaluate_windows(lambda w: [x.fut for x in w[1:]], ws)


def test_flags_are_fractions_of_eval_agents(data_root: Path) -> None:
    ws = windows_for_split("eth", "test", data_root)

    class Flagged:
        def run(self, windows):
            preds = [w.fut.copy() for w in windows]
            flags = [np.zeros(w.n_agents, bool) for w in windows]
            for w, f in zip(windows, flags, strict=True):
                f[~w.eval_mask] = True  # context agents: must not count
                f[np.nonzero(w.eval_mask)[0][0]] = True  # first eval agent of each window
            return MethodOutput(preds, {"fallback": flags})

    res = evaluate_windows(Flagged(), ws)
    assert res["fallback"] == pytest.approx(len(ws) / res["agents"])


def test_oracle_on_real_windows(data_root: Path) -> None:
    ws = [w for s in SPLITS for w in windows_for_split(s, "test", data_root)[:4]]
    for agents in ("all", "eval"):
        res = evaluate_windows(OracleMethod(data_root, agents=agents), ws)
        assert res["ade"] < 0.03 and res["fde"] < 0.06
        assert res["chained"] + res["lost"] + res["swapped"] == pytest.approx(1.0)
        assert res["chained"] >= 0.95
    # hotel's first windows have no crowding: every agent chains, to within sub-pixel error
    hotel = windows_for_split("hotel", "test", data_root)[:5]
    res = evaluate_windows(OracleMethod(data_root), hotel)
    assert res["crowded"] == 0.0 and res["chained"] == 1.0 and res["ade"] < 0.02


def test_oracle_of_the_cv_future_chained_on_vectors_is_cv(data_root: Path) -> None:
    """``future="cv"`` encodes the constant-velocity extrapolation; chained on association
    vectors alone (gate 0) it decodes back to constant velocity where agents are apart."""
    from ssp.models.ssp.decoder import DecoderConfig

    hotel = windows_for_split("hotel", "test", data_root)[:5]
    oracle = OracleMethod(data_root, cfg=DecoderConfig(gate_px=0.0), future="cv")
    for w, got, cv in zip(hotel, oracle(hotel), cv_method(hotel), strict=True):
        ev = w.eval_mask
        assert np.abs(got[ev] - cv[ev]).max() < 1e-3  # metres
    with pytest.raises(ValueError, match="future"):
        OracleMethod(data_root, future="linear")


def _write_zero_model(path: Path) -> Path:
    """A TorchScript model that predicts empty fields (the decoder loses every agent)."""
    import torch

    class Zero(torch.nn.Module):
        def forward(self, occ: torch.Tensor, sem: torch.Tensor, lobs: torch.Tensor):
            b = occ.shape[0]
            return (torch.zeros(b, 12, 3, 64, 64), torch.zeros(b, 12, 5, 64, 64))

    path.mkdir(parents=True, exist_ok=True)
    torch.jit.script(Zero()).save(str(path / "model.pt"))
    (path / "manifest.json").write_text(json.dumps({
        "name": "zero", "version": "0", "raster": RasterSpec().to_dict(),
        "obs_steps": 8, "pred_steps": 12, "uses_semantics": False}))
    return path


def test_model_method_falls_back_to_cv(tmp_path: Path, data_root: Path, capsys) -> None:
    model = _write_zero_model(tmp_path / "zero")
    assert main(["eval", "--method", "model", "--model", str(model), "--split", "eth",
                 "--data", str(data_root), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    cv = evaluate(cv_method, ["eth"], data_root)["eth"]
    assert res["eth"]["fallback"] == 1.0
    assert res["eth"]["ade"] == pytest.approx(cv["ade"]) and res["eth"]["agents"] == 181


def test_cli_json(data_root: Path, capsys) -> None:
    assert main(["eval", "--method", "cv", "--splits", "eth,hotel", "--data", str(data_root),
                 "--json"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out)  # exactly one JSON object on stdout
    assert set(res) == {"eth", "hotel", "average"}
    for v in res.values():
        assert KEYS <= set(v)
    assert res["hotel"]["windows"] == 301 and res["eth"]["agents"] == 181
    assert res["average"]["ade"] == pytest.approx((res["eth"]["ade"] + res["hotel"]["ade"]) / 2)


def test_cli_table_and_errors(data_root: Path, capsys) -> None:
    assert main(["eval", "--method", "linear", "--split", "hotel",
                 "--data", str(data_root)]) == 0
    out = capsys.readouterr().out
    lines = out.strip().splitlines()
    assert lines[0].split()[:3] == ["split", "windows", "agents"]
    assert lines[1].split()[:5] == ["hotel", "301", "1053", "0.256", "0.468"]
    with pytest.raises(SystemExit):
        main(["eval", "--method", "cv", "--splits", "eth,mars"])
    capsys.readouterr()
    assert main(["eval", "--method", "model"]) == 2  # needs --model: one line, exit code 2
    assert capsys.readouterr().err.startswith("ssp: error: eval: --method model needs --model")
    assert main(["eval", "--method", "oracle", "--decoder", "nonsense=1"]) == 2
    assert capsys.readouterr().err.startswith("ssp: error: eval: --decoder expects KEY=VALUE")
