"""`ssp train`: a tiny real run writes checkpoints and logs, and --resume continues it."""

import json
from pathlib import Path

import torch

from ssp.cli import main
from ssp.export import load_checkpoint
from ssp.train import field_loss


def test_train_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["train", "--split", "zara1", "--variant", "ed", "--channels", "8",
            "--epoch-windows", "4", "--batch-size", "2", "--val-windows", "3",
            "--threads", "1", "--no-progress", "--out", str(out)]
    assert main([*args, "--epochs", "1"]) == 0
    for name in ("best.pt", "last.pt", "epoch000.pt", "epoch001.pt", "history.json",
                 "train.log"):
        assert (out / name).is_file()
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [0, 1]  # epoch 0: the untrained prior, validated
    assert history[0]["step"] == 0 and "ade" in history[0]["val"]
    assert main([*args, "--epochs", "2", "--resume"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [0, 1, 2]
    assert history[2]["step"] == 4  # 2 steps per epoch, counted on from the first run
    model, ckpt = load_checkpoint(out / "best.pt")
    assert ckpt["meta"]["split"] == "zara1" and model.cfg.variant == "ed"
    assert ckpt["meta"]["command"].startswith("ssp train --split zara1 --variant ed")


def test_field_loss_known_values() -> None:
    target = torch.zeros(1, 1, 3, 4, 4)
    target[0, 0, 2, 1, 1] = 1.0
    target[0, 0, 0, 1, 1] = 0.5
    pred = torch.zeros(1, 1, 3, 4, 4)
    pred[0, 0, 2, 1, 1] = 0.5  # positive cell off by 0.5
    pred[0, 0, 2, 0, 0] = 0.5  # one false positive
    lp, lo = field_loss(pred, target)
    assert torch.isclose(lp, torch.tensor(0.5))  # (0.25 + 0.25) / 1 positive
    assert torch.isclose(lo, torch.tensor(0.25))  # dx off by 0.5 on the positive cell
