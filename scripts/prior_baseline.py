"""Validation ADE of constant velocity, of its field encoding decoded for real, and of the
*untrained* network (its constant-velocity prior in field space), on the selection windows
`ssp train --split all` uses (300 protocol windows of every scene's val files, seed 0).

    python scripts/prior_baseline.py [--windows 300] [--checkpoint runs/i3-all/best.pt]

Each field row is decoded with the default decoder (``gate_px`` 4: snap to H-map peaks) and
with ``gate_px`` 0 (chain on the association vectors alone); agents the decoder loses get
constant velocity (as in training-time validation; the encoded-CV rows keep the decoder's own
constant-velocity continuation, the oracle's convention).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ssp.core.baselines import constant_velocity
from ssp.data.windows import load_windows
from ssp.evaluation.benchmark import evaluate_windows
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.network import NetConfig, SSPNet
from ssp.models.ssp.oracle import OracleMethod
from ssp.models.ssp.train import evaluate_decoders
from ssp.training.loop import subsample

CFGS = {"gate4": DecoderConfig(), "gate0": DecoderConfig(gate_px=0.0)}


def encoded_cv(windows: list) -> dict[str, dict[str, float]]:
    """Decode the target encoder's fields of every agent's constant-velocity future
    (:class:`ssp.evaluation.benchmark.OracleMethod` with ``future="cv"``)."""
    return {name: evaluate_windows(OracleMethod(cfg=cfg, future="cv"), windows)
            for name, cfg in CFGS.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=300)
    ap.add_argument("--checkpoint", default=None, help="also score a trained checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(2)
    windows = subsample(load_windows("all", "val", None, protocol=True), args.windows)
    err = np.concatenate([np.linalg.norm(constant_velocity(w.tracks[w.eval_mask, :8])
                                         - w.tracks[w.eval_mask, 8:], axis=-1) for w in windows])
    out: dict = {"cv": {"ade": float(err.mean()), "fde": float(err[:, -1].mean())}}
    out["encoded_cv_fields"] = encoded_cv(windows)
    torch.manual_seed(0)
    nets = {"untrained_prior": SSPNet(NetConfig(variant="i3"))}
    if args.checkpoint:
        from ssp.models.ssp.export import load_checkpoint

        nets["checkpoint"] = load_checkpoint(args.checkpoint)[0]
    for name, net in nets.items():
        res = evaluate_decoders(net, windows, {}, list(CFGS.values()))
        out[name] = dict(zip(CFGS, res, strict=True))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
