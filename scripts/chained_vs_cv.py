"""Does a trained checkpoint move agents better than constant velocity where it keeps them?

    python scripts/chained_vs_cv.py CHECKPOINT [--split all] [--windows 300] [--gate 0]
                                    [--assoc 0.05]

On the selection windows of ``ssp train`` (``--windows`` protocol windows of the split's val
files, seed 0), every agent observed at the last step is decoded (as in the service); the
scored agents are split by whether the decoder chained them through all 12 steps. For the
chained ones the model's ADE/FDE is printed next to constant velocity's on the *same* agents,
then the same over the first k steps for agents chained at least k steps, and the mean
confidence per step. A model whose val ADE beats CV only because more agents are lost (and
answered by CV) shows up here as chained ADE >= CV.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ssp.data.windows import load_windows
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.export import load_checkpoint
from ssp.models.ssp.train import decode_windows, view_masks
from ssp.training.loop import subsample


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--split", default="all")
    ap.add_argument("--windows", type=int, default=300)
    ap.add_argument("--gate", type=float, default=0.0)
    ap.add_argument("--assoc", type=float, default=0.05)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_checkpoint(args.checkpoint)[0]
    masks = view_masks(model.cfg.variant == "i4")
    windows = subsample(load_windows(args.split, "val", None, protocol=True), args.windows)
    cfg = DecoderConfig(gate_px=args.gate, assoc_threshold=args.assoc)
    err_m, err_cv, lost_step, conf = [], [], [], []
    for d in decode_windows(model, windows, masks, [cfg]):
        err_m.append(np.linalg.norm(d.pred - d.gt, axis=-1))
        err_cv.append(np.linalg.norm(d.cv - d.gt, axis=-1))
        lost_step.append(d.lost_step)
        conf.append(d.confidence)
    em, ec = np.concatenate(err_m), np.concatenate(err_cv)
    ls, cf = np.concatenate(lost_step), np.concatenate(conf)
    ok = ls < 0
    out = {"checkpoint": args.checkpoint, "split": args.split, "agents": int(len(em)),
           "decoder": cfg.to_dict(), "chained_share": float(ok.mean()),
           "chained": {"model_ade": float(em[ok].mean()), "model_fde": float(em[ok, -1].mean()),
                       "cv_ade": float(ec[ok].mean()), "cv_fde": float(ec[ok, -1].mean())},
           "first_k_steps": {}, "mean_confidence_chained": cf[ok].mean(0).round(3).tolist()}
    for k in (3, 6, 12):
        m = (ls < 0) | (ls >= k)
        out["first_k_steps"][k] = {"agents": int(m.sum()), "model": float(em[m, :k].mean()),
                                   "cv": float(ec[m, :k].mean())}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
