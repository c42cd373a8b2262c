"""Social-LSTM peer: shapes, social grid known values, scene isolation, TorchScript round trip,
the predictor on real windows (also through the service's batch worker), training conventions."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ssp.contracts.predictor import WindowInput
from ssp.core.baselines import constant_velocity
from ssp.core.geometry import Window
from ssp.data.ethucy import view_window
from ssp.data.windows import windows_for_split
from ssp.models.social_lstm.export import build_manifest, export, is_slstm_checkpoint
from ssp.models.social_lstm.model import KIND, SLSTMConfig, SocialLSTM, fill_gaps
from ssp.models.social_lstm.predictor import TrackPredictor
from ssp.models.social_lstm.train import train


def _perturbed(cfg: SLSTMConfig | None = None, seed: int = 0) -> SocialLSTM:
    """A network with random (non-zero) head weights, so it is not constant velocity."""
    torch.manual_seed(seed)
    m = SocialLSTM(cfg or SLSTMConfig(hidden=16, embed=8))
    with torch.no_grad():
        m.head.weight.normal_(0.0, 0.05)
        m.head.bias.normal_(0.0, 0.01)
    return m.eval()


def _walkers(n: int, seed: int = 0, spread: float = 3.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(n, 1, 2, generator=g) * spread
    vel = (torch.rand(n, 1, 2, generator=g) - 0.5) * 0.8
    return (start + vel * torch.arange(8.0).view(1, 8, 1)).float()


def _save(module: torch.nn.Module, d: Path, name: str = "slstm-test") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    torch.jit.script(module).save(str(d / "model.pt"))
    meta = {"split": "all", "command": "test", "seed": 0, "train_files": [], "val_files": [],
            "git_commit": "n/a"}
    (d / "manifest.json").write_text(json.dumps(build_manifest(module, meta, {}, name, "t",
                                                               "n/a")))
    return d


# --- network ----------------------------------------------------------------------------------

def test_shapes_and_empty_input() -> None:
    m = _perturbed()
    out = m(_walkers(5), torch.tensor([2, 3]))
    assert out.shape == (5, 12, 2)
    assert torch.isfinite(out).all()
    assert m(torch.zeros(0, 8, 2), torch.zeros(0, dtype=torch.int64)).shape == (0, 12, 2)


def test_social_grid_known_cells() -> None:
    """4 x 4 cells of 0.5 m, i.e. [-1, 1) m around the agent, flat index row * 4 + col with
    col = floor((dx + 1) / 0.5), row = floor((dy + 1) / 0.5). Hidden state of agent k = k + 1.

    A (0, 0), B (0.25, 0.25), C (1, 0), D (5, 5), E (0.25, 0.25) in another scene:
    A sees B at (+0.25, +0.25) -> cell 10 (C at dx = +1.0 is on the open edge: outside);
    B sees A at (-0.25, -0.25) -> cell 5 and C at (+0.75, -0.25) -> cell 7;
    C sees A at (-1.0, 0) -> cell 8 (closed edge: inside) and B at (-0.75, +0.25) -> cell 8;
    D and E see nobody (too far; other scene).
    """
    m = SocialLSTM(SLSTMConfig(hidden=3, embed=4, grid=4, cell_m=0.5))
    pos = torch.tensor([[0.0, 0.0], [0.25, 0.25], [1.0, 0.0], [5.0, 5.0], [0.25, 0.25]])
    h = torch.arange(1.0, 6.0).view(5, 1).expand(5, 3).clone()
    scene = torch.tensor([0, 0, 0, 0, 1])
    pooled = m.social_pool(pos, h, scene).view(5, 16, 3)
    expect = torch.zeros(5, 16, 3)
    expect[0, 10] = 2.0
    expect[1, 5] = 1.0
    expect[1, 7] = 3.0
    expect[2, 8] = 1.0 + 2.0
    assert torch.equal(pooled, expect)


def test_scenes_do_not_pool_together() -> None:
    """Two scenes in one batch (one block or split in blocks) == each scene alone."""
    a, b = _walkers(6, seed=1), _walkers(9, seed=2)  # both inside 3 m: they would interact
    for block in (512, 6):
        m = _perturbed(SLSTMConfig(hidden=16, embed=8, block_agents=block))
        both = m(torch.cat([a, b]), torch.tensor([6, 9]))
        alone = torch.cat([m(a, torch.tensor([6])), m(b, torch.tensor([9]))])
        torch.testing.assert_close(both, alone, rtol=1e-5, atol=1e-5)


def test_neighbours_matter() -> None:
    """A neighbour inside the grid changes an agent's prediction (pooling is wired in)."""
    m = _perturbed(SLSTMConfig(hidden=16, embed=8))
    with torch.no_grad():
        m.social_embed.weight.normal_(0.0, 0.5)
    a = _walkers(1, seed=3)
    near = a + torch.tensor([0.3, 0.2])
    alone = m(a, torch.tensor([1]))
    pair = m(torch.cat([a, near]), torch.tensor([2]))[:1]
    assert (alone - pair).abs().max() > 1e-4


def test_untrained_residual_network_is_constant_velocity() -> None:
    m = SocialLSTM(SLSTMConfig(hidden=8, embed=4)).eval()
    tr = _walkers(4, seed=4)
    want = constant_velocity(tr.numpy().astype(np.float64))
    np.testing.assert_allclose(m(tr, torch.tensor([4])).detach().numpy(), want, atol=1e-5)


def test_torchscript_round_trip(tmp_path: Path) -> None:
    m = _perturbed(SLSTMConfig(hidden=16, embed=8, residual=False))
    tr = _walkers(7, seed=5)
    counts = torch.tensor([3, 4])
    torch.jit.script(m).save(str(tmp_path / "m.pt"))
    loaded = torch.jit.load(str(tmp_path / "m.pt"))
    with torch.inference_mode():
        torch.testing.assert_close(loaded(tr, counts), m(tr, counts), rtol=1e-6, atol=1e-6)


# --- gaps and the predictor ---------------------------------------------------------------------

def test_fill_gaps_known_values() -> None:
    nan = np.nan
    tr = np.array([
        [[nan, nan], [nan, nan], [2.0, 0.0], [3.0, 0.0], [nan, nan], [5.0, 1.0], [6.0, 1.0],
         [7.0, 1.0]],
        [[nan, nan]] * 7 + [[1.0, 2.0]],
    ])
    out = fill_gaps(tr)
    np.testing.assert_allclose(out[0, :, 0], [0, 1, 2, 3, 4, 5, 6, 7])
    np.testing.assert_allclose(out[0, :, 1], [0, 0, 0, 0, 0.5, 1, 1, 1])
    np.testing.assert_allclose(out[1], np.tile([1.0, 2.0], (8, 1)))
    with pytest.raises(ValueError, match="last position"):
        fill_gaps(np.full((1, 8, 2), np.nan))


@pytest.fixture(scope="module")
def real_window(data_root: Path) -> WindowInput:
    w = next(w for w in windows_for_split("zara1", "test", root=data_root) if w.n_eval >= 4)
    has = np.isfinite(w.obs[:, -1]).all(-1)
    return WindowInput(view_window(w.view, data_root), w.obs[has])


def test_track_predictor_on_a_real_window(tmp_path: Path, real_window: WindowInput) -> None:
    d = _save(SocialLSTM(SLSTMConfig(hidden=16, embed=8)).eval(), tmp_path / "m")
    pred = TrackPredictor.load(d)
    assert (pred.name, pred.obs_steps, pred.pred_steps, pred.step_s) == ("slstm-test", 8, 12,
                                                                          0.4)
    assert pred.manifest["kind"] == KIND and pred.spec.size == 256
    out = pred.predict([real_window])
    wo = out.windows[0]
    n = len(real_window.tracks_m)
    assert wo.positions_m.shape == (n, 12, 2) and wo.confidence.shape == (n, 12)
    assert not wo.lost.any() and (wo.lost_step == -1).all()
    assert set(out.timing_ms) == {"rasterise", "forward", "decode"}
    # untrained residual network = constant velocity, in world metres (centring undone)
    want = constant_velocity(real_window.tracks_m)
    np.testing.assert_allclose(wo.positions_m, want, atol=1e-3)


def test_track_predictor_translation_and_loader_check(tmp_path: Path,
                                                      real_window: WindowInput) -> None:
    pred = TrackPredictor.load(_save(_perturbed(), tmp_path / "m"))
    base = pred.predict([real_window]).windows[0].positions_m
    off = np.array([100.0, -50.0])
    w = real_window.window
    moved = WindowInput(Window(w.x0 + off[0], w.y0 + off[1], w.spec),
                        real_window.tracks_m + off)
    np.testing.assert_allclose(pred.predict([moved]).windows[0].positions_m, base + off,
                               atol=1e-3)
    (tmp_path / "m" / "manifest.json").write_text(json.dumps({"name": "x"}))
    with pytest.raises(ValueError, match="social-lstm"):
        TrackPredictor.load(tmp_path / "m")


def test_track_predictor_through_the_batch_worker(tmp_path: Path,
                                                  real_window: WindowInput) -> None:
    """The service's Batcher concatenates rasterised segments of several jobs and slices the
    forward output per window: results must equal direct predictions."""
    from app.batching import Batcher

    pred = TrackPredictor.load(_save(_perturbed(), tmp_path / "m"))
    w = real_window.window
    other = WindowInput(Window(w.x0 + 3.0, w.y0, w.spec), real_window.tracks_m[:3] + [3.0, 0])
    want = [pred.predict([real_window]).windows[0], pred.predict([other]).windows[0]]
    b = Batcher(pred, max_windows=16, max_wait_s=0.05, name="slstm-test")
    b.start()
    try:
        with b.paused():
            f1 = b.submit([real_window])
            f2 = b.submit([other, real_window], groups=[0, 1])
        r1, r2 = f1.result(10), f2.result(10)
    finally:
        b.stop()
    got = [r1.outputs[0], r2.outputs[0], r2.outputs[1]]
    for g, wnt in zip(got, [want[0], want[1], want[0]], strict=True):
        np.testing.assert_allclose(g.positions_m, wnt.positions_m, atol=1e-5)


# --- training and export ----------------------------------------------------------------------

def _args(out: Path, data_root: Path, epochs: int, resume: bool) -> argparse.Namespace:
    return argparse.Namespace(
        split="eth", variant="slstm", out=str(out), data=str(data_root), epochs=epochs,
        epoch_windows=30, val_windows=8, max_minutes=0.0, batch_size=10, lr=1e-3, lr_step=10,
        lr_gamma=0.5, seed=0, threads=1, resume=resume, no_progress=True, bf16=False,
        hidden=8, embed=4, grid=4, cell_m=0.5, no_residual=False)


def test_train_resume_and_export(tmp_path: Path, data_root: Path) -> None:
    run = tmp_path / "run"
    best = train(_args(run, data_root, 1, False))
    assert best.is_file() and (run / "last.pt").is_file() and (run / "train.log").is_file()
    assert len(json.loads((run / "history.json").read_text())) == 1
    train(_args(run, data_root, 2, True))
    hist = json.loads((run / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2]
    assert (run / "epoch002.pt").is_file()
    assert is_slstm_checkpoint(run / "epoch002.pt")
    m = export(run / "epoch002.pt", tmp_path / "slstm-eth", evaluate_metrics=False)
    assert (m["name"], m["kind"], m["split"], m["net"]["hidden"]) == ("slstm-eth", KIND, "eth", 8)
    pred = TrackPredictor.load(tmp_path / "slstm-eth")
    ck = torch.load(run / "epoch002.pt", weights_only=False)
    eager = SocialLSTM(SLSTMConfig.from_dict(ck["meta"]["net"]))
    eager.load_state_dict(ck["model"])
    tr = _walkers(5, seed=6)
    with torch.inference_mode():
        torch.testing.assert_close(pred.module(tr, torch.tensor([5])),
                                   eager.eval()(tr, torch.tensor([5])))


# --- after the lead's patch: ssp.registry.load_predictor and the service ----------------------

def test_load_predictor_dispatches_on_kind(tmp_path: Path) -> None:
    from ssp.core.geometry import RasterSpec
    from ssp.models.ssp.predictor import FieldPredictor
    from ssp.registry import load_predictor

    assert isinstance(load_predictor(_save(_perturbed(), tmp_path / "s")), TrackPredictor)
    d = tmp_path / "f"
    d.mkdir()
    torch.jit.script(torch.nn.Identity()).save(str(d / "model.pt"))
    for kind in (None, "ssp"):
        manifest = {"name": "f", "raster": RasterSpec().to_dict()}
        if kind:
            manifest["kind"] = kind
        (d / "manifest.json").write_text(json.dumps(manifest))
        assert isinstance(load_predictor(d), FieldPredictor)
    (d / "manifest.json").write_text(json.dumps({"name": "f", "kind": "mystery"}))
    with pytest.raises(ValueError, match="mystery"):
        load_predictor(d)


def test_service_serves_social_lstm(tmp_path: Path) -> None:
    """An untrained Social-LSTM is constant velocity: the service must return exactly that."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    _save(SocialLSTM(SLSTMConfig(hidden=8, embed=4)).eval(), tmp_path / "slstm-all",
          name="slstm-all")
    settings = Settings(model_store=tmp_path, default_model="slstm-all",
                        background_load=False, warmup_passes=1)
    agents = [{"id": "a", "positions": [[0.4 * k, 1.0] for k in range(8)]},
              {"id": "b", "positions": [[3.0, 0.3 * k] for k in range(8)]}]
    with TestClient(create_app(settings)) as c:
        r = c.post("/predict", json={"model": "slstm-all", "scenes": [{"agents": agents}]})
    assert r.status_code == 200, r.text
    out = r.json()["scenes"][0]["agents"]
    assert [a["source"] for a in out] == ["model", "model"]
    np.testing.assert_allclose(out[0]["positions"][-1], [0.4 * 19, 1.0], atol=1e-3)
    np.testing.assert_allclose(out[1]["positions"][0], [3.0, 0.3 * 8], atol=1e-3)
