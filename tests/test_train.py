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


def test_chain_positions_reads_the_encoded_future_and_passes_gradients() -> None:
    """On target fields the differentiable read-out returns the encoded future exactly (two
    agents 1.2 m apart), and the trajectory loss is 0 there and has gradients elsewhere."""
    import numpy as np

    from ssp.fields import encode_targets
    from ssp.train import chain_positions, trajectory_loss

    last = np.array([[20.3, 30.2], [23.1, 30.9]])
    v = np.array([[0.9, 0.3], [-0.2, 1.1]])
    fut = last[:, None] + v[:, None] * np.arange(1, 13)[None, :, None]
    fut[1, 9:] = np.nan  # the second agent leaves the list after step 9
    _, assoc = encode_targets(last, fut, 64)
    a = torch.from_numpy(assoc)[None].requires_grad_(True)
    bidx = torch.zeros(2, dtype=torch.long)
    start = torch.from_numpy(last).float()
    got = chain_positions(a, bidx, start)
    assert torch.allclose(got[0], torch.from_numpy(fut[0]).float(), atol=1e-5)
    assert torch.allclose(got[1, :9], torch.from_numpy(fut[1, :9]).float(), atol=1e-5)
    future = torch.from_numpy(fut).float()
    assert float(trajectory_loss(a, bidx, start, future).detach()) < 1e-5
    shifted = future + 0.5
    loss = trajectory_loss(a, bidx, start, shifted)
    assert abs(float(loss.detach()) - 0.5 * 2 ** 0.5) < 1e-4
    loss.backward()
    assert a.grad is not None and float(a.grad.abs().sum()) > 0
