"""`ssp train`: a tiny real run writes checkpoints and logs, and --resume continues it."""

import json
from pathlib import Path

import torch

from ssp.cli import main
from ssp.models.ssp.export import load_checkpoint
from ssp.models.ssp.train import field_loss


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

    from ssp.models.ssp.fields import encode_targets
    from ssp.models.ssp.train import chain_positions, trajectory_loss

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


def _draws() -> tuple[float, float, float]:
    import random

    import numpy as np

    return random.random(), float(np.random.rand()), float(torch.rand(()))


def test_resume_restores_weights_optimiser_scheduler_and_rng_state(tmp_path: Path) -> None:
    """save_epoch -> resume_state into a fresh model: the same weights, Adam moments and step
    counts, scheduler position and RNG streams; one more training step from the restored state
    equals the step from the original one."""
    import random

    import numpy as np

    from ssp.training.loop import resume_state, save_epoch

    def setup() -> tuple[torch.nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
        m = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Tanh(), torch.nn.Linear(3, 2))
        opt = torch.optim.Adam(m.parameters(), lr=1e-2)
        return m, opt, torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)

    def train_step(m, opt) -> None:
        x = torch.linspace(-1, 1, 20).reshape(5, 4)
        loss = (m(x) - 0.3).pow(2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()

    torch.manual_seed(1)
    model, opt, sched = setup()
    for _ in range(3):
        train_step(model, opt)
        sched.step()
    random.seed(5)
    np.random.seed(6)
    torch.manual_seed(7)
    _draws()  # move the streams off their seeds
    history = [{"epoch": 1, "val": {"ade": 0.7}}]
    state = tmp_path / "last.pt"
    best = save_epoch(tmp_path, state, model, opt, sched, {"split": "x"}, 3, 42, {"ade": 0.5},
                      0.6, history, 0.0)
    assert best == 0.5 and (tmp_path / "best.pt").is_file()
    after_save = _draws()
    torch.manual_seed(99)
    fresh, fresh_opt, fresh_sched = setup()  # other initial weights, no optimiser state
    random.seed(0)
    np.random.seed(0)
    epoch, step, best_r, hist_r, _ = resume_state(state, fresh, fresh_opt, fresh_sched)
    assert (epoch, step, best_r, hist_r) == (3, 42, 0.5, history)
    assert _draws() == after_save
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
    for p, q in zip(model.parameters(), fresh.parameters(), strict=True):
        sa, sb = opt.state[p], fresh_opt.state[q]
        assert float(sa["step"]) == float(sb["step"]) == 3.0
        assert torch.equal(sa["exp_avg"], sb["exp_avg"])
        assert torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
    assert fresh_sched.last_epoch == sched.last_epoch == 3
    assert fresh_opt.param_groups[0]["lr"] == opt.param_groups[0]["lr"] == 5e-3
    train_step(model, opt)
    train_step(fresh, fresh_opt)
    for p, q in zip(model.parameters(), fresh.parameters(), strict=True):
        assert torch.equal(p, q)


def test_resume_without_a_state_file_starts_fresh(tmp_path: Path) -> None:
    from ssp.training.loop import resume_state

    m = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(m.parameters())
    sched = torch.optim.lr_scheduler.StepLR(opt, 1)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    assert resume_state(tmp_path / "missing.pt", m, opt, sched) == (0, 0, float("inf"), [], 0.0)
    assert resume_state(None, m, opt, sched)[0] == 0
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())
