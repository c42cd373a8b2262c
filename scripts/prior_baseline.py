"""Validation ADE of constant velocity and of the *untrained* network (its constant-velocity
prior in field space, decoded for real), on the selection windows `ssp train --split all` uses
(300 protocol windows of every scene's val files, seed 0).

    python scripts/prior_baseline.py [--windows 300] [--checkpoint runs/i3-all/best.pt]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ssp.baselines import constant_velocity
from ssp.network import NetConfig, SSPNet
from ssp.train import evaluate_checkpoint_model, load_windows, subsample


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=300)
    ap.add_argument("--checkpoint", default=None, help="also score a trained checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(2)
    windows = subsample(load_windows("all", "val", None, protocol=True), args.windows)
    err = np.concatenate([np.linalg.norm(constant_velocity(w.tracks[w.eval_mask, :8])
                                         - w.tracks[w.eval_mask, 8:], axis=-1) for w in windows])
    out = {"cv": {"ade": float(err.mean()), "fde": float(err[:, -1].mean())}}
    torch.manual_seed(0)
    out["untrained_prior"] = evaluate_checkpoint_model(SSPNet(NetConfig(variant="i3")), windows, {})
    if args.checkpoint:
        from ssp.export import load_checkpoint

        out["checkpoint"] = evaluate_checkpoint_model(load_checkpoint(args.checkpoint)[0],
                                                      windows, {})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
