"""Export: TorchScript + manifest; parity of exported and eager fields and decoded tracks."""

import json
from pathlib import Path

import numpy as np
import torch

from ssp.data import windows_for_split
from ssp.decoder import decode
from ssp.ethucy import view_window
from ssp.export import choose_decoder, export, load_checkpoint
from ssp.inference import FieldPredictor, WindowInput, last_two
from ssp.network import NetConfig, SSPNet


def _checkpoint(tmp_path: Path, variant: str = "i3") -> Path:
    torch.manual_seed(0)
    cfg = NetConfig(variant=variant, enc_channels=8, dec_channels=8, nl_channels=4,
                    head_channels=8)
    net = SSPNet(cfg)
    with torch.no_grad():  # non-trivial confidences and velocity changes (motion head:
        # channels p_loc, p_assoc, dvx, dvy, 4 sub-pixels each) so parity covers every path
        net.head[2].bias[0:8] = 0.5
        net.head[2].weight[8:16].normal_(0.0, 0.05)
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
