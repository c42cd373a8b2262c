"""A read-out model with known modes for the service tests: an untrained read-out (constant
velocity) whose mode head has zero weights and known biases (three lateral offsets -0.1 k, 0,
+0.1 k metres at step k, logits 2, 1, 0, standard deviation 0.2 m), a calibration (temperature,
per-step factors) and a CV scale mixture in its manifest."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ssp.core.geometry import RasterSpec
from ssp.models.ssp.modes import ModesConfig, ModesNet
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet

TEMP = 1.0
SCALES = [1.0 + 0.1 * k for k in range(12)]
CV_BLOCK = {"along": [0.04 * (k + 1) ** 2 for k in range(12)],
            "across": [0.01 * (k + 1) ** 2 for k in range(12)],
            "still": [0.02 * (k + 1) ** 2 for k in range(12)], "scales": [2.0] * 12}
CV_MODES = {"factors": [0.5, 1.0, 4.0], "weights": [0.3, 0.6, 0.1]}
STEPS = np.arange(1, 13)


def modes_net() -> ModesNet:
    torch.manual_seed(0)
    net = ModesNet(NetConfig(variant="ed", enc_channels=8, dec_channels=8), ReadoutConfig(),
                   ModesConfig(components=3, rank=1))
    mh = net.mode_head
    with torch.no_grad():
        mh.proj.weight.zero_()
        mh.proj.bias.zero_()
        mh.proj.bias[:3] = torch.tensor([2.0, 1.0, 0.0])  # logits
        mh.proj.bias[3::3] = torch.tensor([-1.0, 0.0, 1.0])  # each mode's one coefficient
        mh.basis.zero_()
        mh.basis[0, 1::2] = 0.1 * torch.arange(1, 13, dtype=torch.float32)  # across, 0.1 k
        mh.log_sigma.fill_(math.log(0.2))
    return net.eval()


def write_net(store: Path, name: str, module: torch.nn.Module, modes: bool) -> None:
    d = store / name
    d.mkdir(parents=True)
    torch.jit.script(module).save(str(d / "model.pt"))
    manifest = {"name": name, "version": "0.0.1-test", "kind": "ssp", "readout": "agent",
                "variant": "ed", "obs_steps": 8, "pred_steps": 12, "step_s": 0.4,
                "raster": RasterSpec().to_dict(), "uses_semantics": False,
                "calibration": {"model_scales": [1.0] * 12, "cv": CV_BLOCK}}
    if modes:
        manifest["modes"] = {"components": 3, "rank": 1, "cv_modes": CV_MODES,
                             "calibration": {"temperature": TEMP, "scales": SCALES}}
    (d / "manifest.json").write_text(json.dumps(manifest))


def write_modes_model(store: Path, name: str = "ssp-modes") -> Path:
    """:func:`modes_net` as a model of the store, with its modes block."""
    write_net(store, name, modes_net(), True)
    return store / name


def base_net(net: ModesNet) -> ReadoutNet:
    """The read-out of ``net`` without its mode head (the same weights)."""
    base = ReadoutNet(net.cfg, net.readout_cfg)
    base.load_state_dict({k: v for k, v in net.state_dict().items() if k in base.state_dict()})
    return base.eval()
