"""Validation ADE of constant velocity, of its field encoding decoded for real, and of the
*untrained* network (its constant-velocity prior in field space), on the selection windows
`ssp train --split all` uses (300 protocol windows of every scene's val files, seed 0).

    python scripts/prior_baseline.py [--windows 300] [--checkpoint runs/i3-all/best.pt]

Each field row is decoded with the default decoder (``gate_px`` 4: snap to H-map peaks) and
with ``gate_px`` 0 (chain on the association vectors alone); agents the decoder loses get
constant velocity (as in training-time validation).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ssp.baselines import constant_velocity
from ssp.decoder import DecoderConfig, decode
from ssp.ethucy import view_window
from ssp.fields import encode_targets
from ssp.geometry import DEFAULT_SPEC
from ssp.inference import last_two
from ssp.network import NetConfig, SSPNet
from ssp.train import evaluate_decoders, load_windows, subsample

CFGS = {"gate4": DecoderConfig(), "gate0": DecoderConfig(gate_px=0.0)}


def encoded_cv(windows: list) -> dict[str, dict[str, float]]:
    """Decode the target encoder's fields of every agent's constant-velocity future."""
    out = {}
    for name, cfg in CFGS.items():
        errs, lost = [], 0
        for w in windows:
            win = view_window(w.view)
            obs = win.world_to_pixel(w.tracks[:, :8])
            last, prev = last_two(obs)
            ok = np.isfinite(obs[:, 7]).all(-1)
            vel = np.nan_to_num(last - prev)
            fut = last[ok][:, None] + vel[ok][:, None] * np.arange(1, 13)[None, :, None]
            s = DEFAULT_SPEC.field_stride
            loc, assoc = encode_targets(last[ok] / s, fut / s, DEFAULT_SPEC.field_size)
            ev = w.eval_mask
            el, ep = last_two(win.world_to_pixel(w.tracks[ev, :8]))
            res = decode(loc, assoc, el, ep, DEFAULT_SPEC, cfg)
            pred = win.pixel_to_world(res.positions_px)
            is_lost = res.status != 0
            pred[is_lost] = constant_velocity(w.tracks[ev, :8])[is_lost]
            lost += int(is_lost.sum())
            errs.append(np.linalg.norm(pred - w.tracks[ev, 8:], axis=-1))
        e = np.concatenate(errs)
        out[name] = {"ade": float(e.mean()), "fde": float(e[:, -1].mean()),
                     "lost": lost / len(e)}
    return out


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
        from ssp.export import load_checkpoint

        nets["checkpoint"] = load_checkpoint(args.checkpoint)[0]
    for name, net in nets.items():
        res = evaluate_decoders(net, windows, {}, list(CFGS.values()))
        out[name] = dict(zip(CFGS, res, strict=True))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
