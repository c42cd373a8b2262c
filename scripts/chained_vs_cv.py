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

from ssp.baselines import constant_velocity
from ssp.decoder import DecoderConfig, decode
from ssp.ethucy import view_window
from ssp.export import load_checkpoint
from ssp.geometry import DEFAULT_SPEC
from ssp.inference import last_two
from ssp.train import collate, load_windows, make_sample, subsample, view_masks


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
    with torch.inference_mode():
        for i in range(0, len(windows), 20):
            chunk = windows[i:i + 20]
            occ, sem, lobs, _, _ = collate([make_sample(w, masks, targets=False) for w in chunk])
            loc, assoc = model(occ, sem, lobs)
            loc_np, assoc_np = loc.float().numpy(), assoc.float().numpy()
            for j, w in enumerate(chunk):
                win = view_window(w.view)
                sel = np.isfinite(w.tracks[:, 7]).all(-1)
                ev = w.eval_mask[sel]
                last, prev = last_two(win.world_to_pixel(w.tracks[sel, :8]))
                res = decode(loc_np[j], assoc_np[j], last, prev, DEFAULT_SPEC, cfg)
                gt = w.tracks[sel][ev, 8:]
                pred = win.pixel_to_world(res.positions_px)[ev]
                err_m.append(np.linalg.norm(pred - gt, axis=-1))
                err_cv.append(np.linalg.norm(constant_velocity(w.tracks[sel, :8])[ev] - gt,
                                             axis=-1))
                lost_step.append(res.lost_step[ev])
                conf.append(res.confidence[ev])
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
