"""ssp train --readout modes -> ssp export -> ssp eval --modes on a few windows of eth (the shipped
ssp-eth as the frozen base, two tiny epochs): the export keeps the base's answer to the bit, its
manifest's modes metrics are what ``ssp eval --method model --modes`` measures again (largest
difference 0), and the exported model serves modes through the registry."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

import ssp.evaluation.modes_run as modes_run
import ssp.evaluation.multimodal as multimodal
import ssp.models.ssp.export_modes as export_modes
import ssp.models.ssp.train_modes as train_modes
from ssp.cli import main as ssp_main
from ssp.data.windows import load_windows, windows_for_split
from ssp.registry import load_predictor

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def few_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every loader the modes code uses sees its first few windows only; a 3-point scale grid."""
    monkeypatch.setattr(train_modes, "load_windows", lambda *a, **k: load_windows(*a, **k)[:8])
    monkeypatch.setattr(export_modes, "load_windows", lambda *a, **k: load_windows(*a, **k)[:6])
    monkeypatch.setattr(modes_run, "windows_for_split",
                        lambda *a, **k: windows_for_split(*a, **k)[:6])
    monkeypatch.setattr(multimodal, "SCALE_GRID", (0.5, 1.0, 2.0))


def test_train_export_eval_reproduces(tmp_path: Path, few_windows: None,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = argparse.Namespace(
        split="eth", base=str(REPO / "model_store" / "ssp-eth"), out=str(run), data=None,
        seed=0, threads=1, components=20, rank=8, aug_passes=2, scale_aug=0.15, epochs=2,
        batch_size=32, lr=1e-3, lr_step=15, lr_gamma=0.5, nll_weight=0.1, ce_weight=1.0,
        max_minutes=1.0, resume=True, argv=["train", "--readout", "modes"])
    best = train_modes.train_modes(args)
    assert (run / "features.pt").is_file() and best.is_file()
    hist = json.loads((run / "history.json").read_text())
    assert hist[0]["epoch"] == 0 and "ade" in hist[0]["val"]
    out = tmp_path / "model"
    m = export_modes.export_modes(best, out)
    assert m["modes"]["parity"] == {"max_position_diff_px": 0.0, "max_covariance_diff_px2": 0.0}
    assert set(m["modes"]["calibration"]) >= {"temperature", "scales"}
    assert len(m["modes"]["cv_modes"]["weights"]) == 20
    test = m["modes"]["metrics"]["test"]
    assert test["min_ade_20"] <= test["min_ade_6"] <= test["min_ade_1"]
    base = json.loads((REPO / "model_store" / "ssp-eth" / "manifest.json").read_text())
    assert m["calibration"] == base["calibration"] and m["metrics"] == base["metrics"]
    pred = load_predictor(out)
    assert pred.max_modes == 20
    torch.set_num_threads(1)
    assert ssp_main(["eval", "--method", "model", "--model", str(out), "--modes",
                     "--json"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["largest_difference"] == 0.0
    assert printed["test"]["min_ade_20"] == test["min_ade_20"]


def test_eval_modes_refuses_a_model_without_modes(capsys: pytest.CaptureFixture[str]) -> None:
    code = ssp_main(["eval", "--method", "model", "--model",
                     str(REPO / "model_store" / "ssp-i3-eth"), "--modes"])
    assert code != 0
    assert "has no modes" in capsys.readouterr().err
