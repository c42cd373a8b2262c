"""Export: TorchScript + manifest; parity of exported and eager fields and decoded tracks, and
the exported model's predictions in metres against an independent constant-motion reference."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ssp.contracts.predictor import WindowInput
from ssp.core.geometry import Window
from ssp.core.tracks import last_two
from ssp.data.ethucy import view_window
from ssp.data.windows import windows_for_split
from ssp.models.ssp import export as export_mod
from ssp.models.ssp.decoder import decode
from ssp.models.ssp.export import choose_decoder, export, load_checkpoint
from ssp.models.ssp.network import MOTION_SCALE, NetConfig, SSPNet
from ssp.models.ssp.predictor import FieldPredictor


def _checkpoint(tmp_path: Path, variant: str = "i3",
                motion_bias: tuple[float, float] | None = None) -> Path:
    """A tiny checkpoint; with ``motion_bias`` the head's last layer has zero weights and the
    bias ``(dvx, dvy)`` on the velocity-change channels: a known constant velocity change."""
    torch.manual_seed(0)
    cfg = NetConfig(variant=variant, enc_channels=8, dec_channels=8, nl_channels=4,
                    head_channels=8)
    net = SSPNet(cfg)
    with torch.no_grad():  # non-trivial confidences and velocity changes (motion head:
        # channels p_loc, p_assoc, dvx, dvy, 4 sub-pixels each) so parity covers every path
        if motion_bias is None:
            net.head[2].bias[0:8] = 0.5
            net.head[2].weight[8:16].normal_(0.0, 0.05)
        else:
            net.head[2].weight.zero_()
            net.head[2].bias.zero_()
            net.head[2].bias[8:12] = motion_bias[0]
            net.head[2].bias[12:16] = motion_bias[1]
    meta = {"split": "eth", "variant": variant, "net": cfg.to_dict(), "seed": 0,
            "command": "ssp train --split eth", "train_files": ["a"], "val_files": ["b"],
            "git_commit": "test", "lr": 1e-3, "batch_size": 20}
    p = tmp_path / "ckpt.pt"
    torch.save({"model": net.state_dict(), "meta": meta, "epoch": 1, "val": None}, p)
    return p


def test_export_parity_and_manifest(tmp_path: Path) -> None:
    ckpt = _checkpoint(tmp_path)
    out = tmp_path / "model"
    manifest = export(ckpt, out, evaluate_metrics=False)
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest
    for key in ("name", "version", "variant", "obs_steps", "pred_steps", "step_s", "raster",
                "fields", "decoder", "split", "training"):
        assert key in on_disk
    assert on_disk["obs_steps"] == 8 and on_disk["pred_steps"] == 12
    assert on_disk["step_s"] == 0.4 and on_disk["name"] == "ssp-i3-eth"

    scripted = torch.jit.load(str(out / "model.pt"))  # plain torch, no project classes
    eager, _ = load_checkpoint(ckpt)
    w = windows_for_split("eth", "test", protocol=True)[10]
    win = view_window(w.view)
    pred = FieldPredictor.load(out)
    item = WindowInput(win, w.obs[np.isfinite(w.obs[:, 7]).all(-1)])
    occ, sem, lobs = pred.rasterise([item])
    with torch.no_grad():
        loc_s, assoc_s = scripted(occ, sem, lobs)
        loc_e, assoc_e = eager(occ, sem, lobs)
    torch.testing.assert_close(loc_s, loc_e, atol=1e-4, rtol=0)
    torch.testing.assert_close(assoc_s, assoc_e, atol=1e-4, rtol=0)

    last, prev = last_two(win.world_to_pixel(item.tracks_m))
    r_s = decode(loc_s[0].numpy(), assoc_s[0].numpy(), last, prev)
    r_e = decode(loc_e[0].numpy(), assoc_e[0].numpy(), last, prev)
    np.testing.assert_allclose(r_s.positions_px, r_e.positions_px, atol=1e-3)
    np.testing.assert_array_equal(r_s.status, r_e.status)

    out_b = pred.predict([item])
    assert out_b.windows[0].positions_m.shape == (len(item.tracks_m), 12, 2)
    assert set(out_b.timing_ms) == {"rasterise", "forward", "decode"}


def test_choose_decoder_prefers_gate_zero_only_within_the_tie() -> None:
    rows = [{"gate_px": 4.0, "ade": 0.4700}, {"gate_px": 0.0, "ade": 0.4715},
            {"gate_px": 0.0, "ade": 0.4712}, {"gate_px": 1.5, "ade": 0.4690}]
    assert choose_decoder(rows, tie_m=0.0025) == {"gate_px": 0.0, "ade": 0.4712}
    assert choose_decoder(rows, tie_m=0.001) == {"gate_px": 1.5, "ade": 0.4690}
    assert choose_decoder(rows[:1]) == rows[0]


def test_exported_model_predicts_a_known_motion_in_metres(tmp_path: Path) -> None:
    """Logic, not parity: an exported model whose head outputs a constant velocity change ``b``
    moves every agent by ``v + MOTION_SCALE * b`` cells (0.4 m) per step, so through
    rasterise -> TorchScript forward -> decode -> metres each prediction is
    ``last + k (v + 0.04 b)`` m, in a window placed off the origin."""
    b = (0.5, -0.25)
    ckpt = _checkpoint(tmp_path, motion_bias=b)
    out = tmp_path / "model"
    export(ckpt, out, evaluate_metrics=False)
    pred = FieldPredictor.load(out)
    win = Window(-31.0, 7.5)
    last = np.array([[10.0, 12.0], [16.0, 9.0], [6.0, 20.0]]) + win.origin
    vel = np.array([[0.5, 0.15], [-0.3, 0.4], [0.08, -0.04]])  # m per step
    tracks = last[:, None] - vel[:, None] * np.arange(7, -1, -1)[None, :, None]
    res = pred.predict([WindowInput(win, tracks)]).windows[0]
    step = vel + MOTION_SCALE * np.array(b) * 0.4
    want = last[:, None] + step[:, None] * np.arange(1, 13)[None, :, None]
    assert not res.lost.any()
    np.testing.assert_allclose(res.positions_m, want, atol=0.05)  # half a pixel
    assert (res.confidence > 0.5).all()


def test_rescript_readout_keeps_the_function_and_refuses_a_different_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A shipped read-out model rebuilt from its own weights: same outputs as the file it
    replaced (to 1e-3 px), the manifest's hash of the new file and a record of the old one;
    with a bound no rebuild can meet, nothing is written."""
    src = Path(__file__).resolve().parent.parent / "model_store" / "ssp-hotel"
    dst = tmp_path / "ssp-hotel"
    shutil.copytree(src, dst)
    old_bytes = (dst / "model.pt").read_bytes()
    old = torch.jit.load(str(dst / "model.pt")).eval()

    monkeypatch.setattr(export_mod, "RESCRIPT_ATOL", -1.0)
    with pytest.raises(ValueError, match="differs"):
        export_mod.rescript_readout(dst)
    assert (dst / "model.pt").read_bytes() == old_bytes
    monkeypatch.undo()

    man = export_mod.rescript_readout(dst)
    new_bytes = (dst / "model.pt").read_bytes()
    assert man["model_sha256"] == hashlib.sha256(new_bytes).hexdigest()
    assert man["rescripted"]["from_sha256"] == hashlib.sha256(old_bytes).hexdigest()
    on_disk = json.loads((dst / "manifest.json").read_text())
    assert on_disk["model_sha256"] == man["model_sha256"]
    assert on_disk["calibration"] == json.loads((src / "manifest.json").read_text())["calibration"]
    new = torch.jit.load(str(dst / "model.pt")).eval()
    g = torch.Generator().manual_seed(3)
    occ = (torch.rand(1, 8, 256, 256, generator=g) > 0.99).float()
    tracks = torch.rand(1, 30, 1, 2, generator=g) * 200 + 28 + torch.arange(
        8, dtype=torch.float32).view(1, 1, 8, 1) * torch.randn(1, 30, 1, 2, generator=g) * 3
    with torch.inference_mode():
        (p0, c0), (p1, c1) = old(occ, torch.zeros(1, 5, 256, 256), tracks), new(
            occ, torch.zeros(1, 5, 256, 256), tracks)
    torch.testing.assert_close(p1, p0, atol=1e-3, rtol=0)
    torch.testing.assert_close(c1, c0, atol=1e-3, rtol=1e-4)
