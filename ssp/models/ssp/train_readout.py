"""Training of the agent read-out network (:mod:`ssp.models.ssp.readout`):
``ssp train --readout agent``.

Samples are the same scene windows as the field network's (every agent visible, the view's fixed
raster window, a random square symmetry per sample; :func:`ssp.models.ssp.train.make_sample`'s
conventions). The agents predicted are those observed at the last step with at least two
observations (those with one are the service's "standing still" fallback); each is scored on the
future steps it is listed at.

Loss, in metres: the mean Euclidean error of the predicted positions over every present
(agent, step) (the training ADE), plus ``nll_weight`` times the mean Gaussian negative
log-likelihood of the errors under the predicted covariances, with the positions detached there
(the covariances learn to describe the errors; they do not pull the positions).

Model selection: validation ADE (metres) of the split's val files under the evaluation protocol,
every agent observed at the last step predicted (single observations stand still, as the service
answers), before training (epoch 0, constant velocity) and after every epoch of
``--epoch-windows`` windows. ``--max-minutes`` is honoured within an epoch: the run validates and
stops at the first step past the budget.
"""

from __future__ import annotations

import argparse
import json
import logging
import random
import shlex
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.core.constants import OBS_STEPS, PRED_STEPS
from ssp.core.geometry import DEFAULT_SPEC, dihedral_array, dihedral_pixels
from ssp.data.ethucy import data_dir
from ssp.data.windows import (
    SceneWindow,
    load_windows,
    placement,
    predicted,
    split_files,
)
from ssp.models.ssp.mixing import (
    epoch_order,
    load_init,
    source_array,
    val_by_source,
    validate_sources,
)
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.raster import rasterize
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet, gaussian_nll
from ssp.models.ssp.train import view_masks
from ssp.training.loop import git_commit, resume_state, save_epoch

log = logging.getLogger(__name__)

OBS, PRED = OBS_STEPS, PRED_STEPS


@dataclass
class TrackSample:
    occupancy: np.ndarray  # [8, S, S] uint8
    semantics: np.ndarray  # [5, S, S] uint8
    tracks: np.ndarray  # [N, 8, 2] px of the predicted agents (NaN = missing)
    future: np.ndarray  # [N, 12, 2] px (NaN = not listed)
    scored: np.ndarray  # [N] bool: protocol agent (present in all 20 steps)


def predicted_rows(obs: np.ndarray) -> np.ndarray:
    """``obs [M, 8, 2]`` -> ``[M]`` bool: observed at the last step and at least once before."""
    ok = np.isfinite(obs).all(-1)
    return ok[:, -1] & (ok.sum(1) >= 2)


def make_track_sample(w: SceneWindow, masks: dict[str, np.ndarray], k: int = 0,
                      flip: bool = False, scale: float = 1.0,
                      jitter_m: np.ndarray | None = None) -> TrackSample:
    """Rasterise one window (optionally under a square symmetry, and scaled by ``scale`` about
    the window centre: speeds and distances alike; ``jitter_m [M, 8, 2]`` is added to the
    observed positions only, the way a tracker's noise is) and list its agents."""
    spec = DEFAULT_SPEC
    px = placement(w).world_to_pixel(w.tracks)  # [M, 20, 2]
    if jitter_m is not None:
        px[:, :OBS] += jitter_m / spec.resolution
    if scale != 1.0:
        px = spec.size / 2 + (px - spec.size / 2) * scale
    if k or flip:
        px = dihedral_pixels(px, k, flip, spec.size)
    occ = rasterize(px[:, :OBS], spec)
    rows = predicted(w, predicted_rows(px[:, :OBS]))
    sem = masks.get(w.view)
    if sem is None:
        sem = np.zeros((5, spec.size, spec.size), np.uint8)
    elif k or flip:
        sem = dihedral_array(sem, k, flip)
    return TrackSample(occ, sem, px[rows, :OBS].astype(np.float32),
                       px[rows, OBS:].astype(np.float32), w.eval_mask[rows])


def jitter_draw(rng: np.random.Generator, w: SceneWindow, args: argparse.Namespace
                ) -> np.ndarray | None:
    """Observation noise for one window (``--obs-noise X``): Gaussian, one standard deviation
    drawn in ``[0, X]`` metres per window; None (and no draw) when X is 0."""
    amount = getattr(args, "obs_noise", 0.0)
    if not amount:
        return None
    return rng.normal(0.0, rng.uniform(0.0, amount), (w.n_agents, OBS, 2))


def scale_draw(rng: np.random.Generator, amount: float) -> float:
    """A random scale in ``[1 - amount, 1 + amount]`` (1 when ``amount`` is 0)."""
    return float(1.0 + rng.uniform(-amount, amount)) if amount else 1.0


def collate_tracks(samples: list[TrackSample]) -> tuple[torch.Tensor, ...]:
    """``(occupancy [B,8,S,S], semantics [B,5,S,S], tracks [B,N,8,2], future [B,N,12,2],
    scored [B,N])``, agents padded to the batch's largest count with NaN rows."""
    n = max(1, max(len(s.tracks) for s in samples))
    b = len(samples)
    tr = np.full((b, n, OBS, 2), np.nan, np.float32)
    fut = np.full((b, n, PRED, 2), np.nan, np.float32)
    scored = np.zeros((b, n), bool)
    for i, s in enumerate(samples):
        tr[i, :len(s.tracks)] = s.tracks
        fut[i, :len(s.tracks)] = s.future
        scored[i, :len(s.tracks)] = s.scored
    occ = torch.from_numpy(np.stack([s.occupancy for s in samples])).float()
    sem = torch.from_numpy(np.stack([s.semantics for s in samples])).float()
    return occ, sem, torch.from_numpy(tr), torch.from_numpy(fut), torch.from_numpy(scored)


def readout_loss(pos: torch.Tensor, cov: torch.Tensor, future: torch.Tensor, px_m: float,
                 nll_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Training ADE (metres) + ``nll_weight`` x Gaussian NLL (metres) over present steps."""
    ok = torch.isfinite(future).all(-1)
    n = ok.sum().clamp(min=1)
    err = (pos - torch.nan_to_num(future)) * px_m
    ade = (torch.linalg.vector_norm(err, dim=-1) * ok).sum() / n
    nll = (gaussian_nll(err.detach(), cov * (px_m * px_m)) * ok).sum() / n
    return ade + nll_weight * nll, {"ade": ade.item(), "nll": nll.item()}


def predict_windows(model: ReadoutNet, windows: list[SceneWindow], masks: dict[str, np.ndarray],
                    batch: int = 16) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Eager predictions for protocol windows: per window ``(pred [E,12,2] m, cov [E,12,3] m^2,
    gt [E,12,2] m, modelled [E] bool)`` of its scored agents; agents the model does not
    predict (one observation) stand still with NaN covariance."""
    out = []
    px_m = DEFAULT_SPEC.resolution
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for i in range(0, len(windows), batch):
                chunk = windows[i:i + batch]
                samples = [make_track_sample(w, masks) for w in chunk]
                occ, sem, tr, _, _ = collate_tracks(samples)
                pos, cov = model(occ, sem, tr)
                for j, w in enumerate(chunk):
                    win = placement(w)
                    rows = predicted(w, predicted_rows(w.tracks[:, :OBS]))
                    ev = w.eval_mask
                    pred = np.repeat(w.tracks[:, OBS - 1:OBS], PRED, axis=1)
                    c = np.full((len(ev), PRED, 3), np.nan)
                    m = int(rows.sum())
                    pred[rows] = win.pixel_to_world(pos[j, :m].double().numpy())
                    c[rows] = cov[j, :m].double().numpy() * px_m * px_m
                    out.append((pred[ev], c[ev], w.tracks[ev, OBS:], rows[ev]))
    finally:
        model.train(was_training)
    return out


def modelled_errors(model: ReadoutNet, windows: list[SceneWindow], masks: dict[str, np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`predict_windows` of the agents the model predicts, pooled over the windows:
    ``(err [n,12,2] m, cov [n,12,3] m^2, obs [n,8,2] m)`` (prediction minus truth, the model's
    own covariances, the observed tracks), what the calibration fits and measures."""
    res = predict_windows(model, windows, masks)
    mod = np.concatenate([r[3] for r in res])
    err = np.concatenate([r[0] - r[2] for r in res])[mod]
    cov = np.concatenate([r[1] for r in res])[mod]
    obs = np.concatenate([w.obs[w.eval_mask] for w in windows])[mod]
    return err, cov, obs


def validate(model: ReadoutNet, windows: list[SceneWindow], masks: dict[str, np.ndarray]
             ) -> dict[str, float]:
    """Validation ADE/FDE (metres) and mean NLL of the modelled agents."""
    res = predict_windows(model, windows, masks)
    pred = np.concatenate([r[0] for r in res])
    cov = np.concatenate([r[1] for r in res])
    gt = np.concatenate([r[2] for r in res])
    err = np.linalg.norm(pred - gt, axis=-1)
    mod = np.concatenate([r[3] for r in res])
    nll = gaussian_nll(torch.from_numpy(pred[mod] - gt[mod]), torch.from_numpy(cov[mod]))
    return {"ade": float(err.mean()), "fde": float(err[:, -1].mean()),
            "nll": float(nll.mean()), "agents": int(len(gt))}


def _run_meta(args: argparse.Namespace, cfg: NetConfig, rcfg: ReadoutConfig, root: Path
              ) -> dict[str, Any]:
    """The checkpoints' ``meta``: how to rebuild and reproduce the run."""
    return {
        "split": args.split, "variant": args.variant, "readout": "agent", "net": cfg.to_dict(),
        "readout_cfg": rcfg.to_dict(), "seed": args.seed,
        "command": "ssp " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
        "train_files": split_files(args.split, "train", root),
        "val_files": split_files(args.split, "val", root),
        "git_commit": git_commit(), "lr": args.lr, "batch_size": args.batch_size,
        "nll_weight": args.nll_weight, "epoch_windows": args.epoch_windows,
        "max_minutes": args.max_minutes, "scale_aug": args.scale_aug, "bf16": args.bf16,
        "ethucy_share": getattr(args, "ethucy_share", None),
        "obs_noise": getattr(args, "obs_noise", 0.0),
        "freeze_trunk": getattr(args, "freeze_trunk", False),
    }


def _batches(rng: np.random.Generator, train_w: list[SceneWindow], masks: dict[str, np.ndarray],
             args: argparse.Namespace, sources: np.ndarray) -> Iterator[list[TrackSample]]:
    """One epoch's batches of augmented samples, drawn from ``rng`` lazily (batch by batch);
    the windows by :func:`ssp.models.ssp.mixing.epoch_order`."""
    order = epoch_order(rng, sources, args.epoch_windows, getattr(args, "ethucy_share", 0.5))
    for bi in range(len(order) // args.batch_size):
        idx = order[bi * args.batch_size:(bi + 1) * args.batch_size]
        yield [make_track_sample(train_w[i], masks, k=int(rng.integers(4)),
                                 flip=bool(rng.integers(2)),
                                 scale=scale_draw(rng, args.scale_aug),
                                 jitter_m=jitter_draw(rng, train_w[i], args)) for i in idx]


def _step(model: ReadoutNet, opt: torch.optim.Optimizer, samples: list[TrackSample],
          args: argparse.Namespace) -> tuple[float, dict[str, float]]:
    """One optimiser step on a batch; returns the loss and its parts."""
    occ, sem, tr, fut, _ = collate_tracks(samples)
    # bf16 autocast (--bf16) for the dense trunk only; the agent head runs in fp32
    # --freeze-trunk: the dense trunk runs without gradients (its weights stay the --init's)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16), \
            torch.set_grad_enabled(not getattr(args, "freeze_trunk", False)):
        feats = model.features(occ, sem)
    pos, cov = model.agent_head(feats.float(), tr)
    loss, parts = readout_loss(pos, cov, fut, DEFAULT_SPEC.resolution, args.nll_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    return loss.item(), parts


def train_readout(args: argparse.Namespace) -> Path:
    """Run (or resume) a training run of the agent read-out network; returns ``best.pt``."""
    out = Path(args.out or f"runs/agent-{args.variant}-{args.split}")
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    root = data_dir(args.data)
    cfg = NetConfig(variant=args.variant, enc_channels=args.channels, dec_channels=args.channels)
    rcfg = ReadoutConfig(context=not args.no_context)
    model = ReadoutNet(cfg, rcfg)
    params = (model.agent_head if getattr(args, "freeze_trunk", False) else model).parameters()
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=args.lr_step, gamma=args.lr_gamma)
    masks = view_masks(args.variant == "i4")
    if masks and args.scale_aug:
        raise ValueError("--scale-aug rescales tracks but not the semantic maps: not with i4")
    init = load_init(model, args.init) if getattr(args, "init", None) else None
    train_w = load_windows(args.split, "train", root, protocol=False)
    sources = source_array(train_w)
    val_groups = val_by_source(load_windows(args.split, "val", root, protocol=True),
                               args.val_windows)
    val_w = [w for ws in val_groups.values() for w in ws]
    log.info("split %s: %d train windows, %d val windows; agent read-out %s (context %s); "
             "%d params", args.split, len(train_w), len(val_w), args.variant, rcfg.context,
             sum(p.numel() for p in model.parameters()))
    state_path = out / "last.pt"
    epoch0, step, best, history, elapsed0 = resume_state(
        state_path if args.resume else None, model, opt, sched)
    meta = _run_meta(args, cfg, rcfg, root)
    if init:
        meta["init"] = init
    t_start = time.time() - elapsed0

    def over_budget() -> bool:
        return bool(args.max_minutes) and (time.time() - t_start) / 60 > args.max_minutes

    def end_epoch(epoch: int, train_parts: dict[str, float]) -> float:
        val = validate_sources(lambda ws: validate(model, ws, masks), val_groups)
        rec = {"epoch": epoch, "step": step, "elapsed_min": (time.time() - t_start) / 60,
               "lr": opt.param_groups[0]["lr"], "train": train_parts, "val": val}
        history.append(rec)
        log.info("epoch %d%s done: %s", epoch, " (untrained)" if epoch == 0 else "",
                 json.dumps(rec))
        return save_epoch(out, state_path, model, opt, sched, meta, epoch, step, val, best,
                          history, t_start)

    if not history:
        best = end_epoch(0, {})
    for epoch in range(epoch0, args.epochs):
        if over_budget():
            break
        model.train()
        sums: dict[str, float] = {}
        done = 0
        for samples in _batches(np.random.default_rng(args.seed + epoch + 1), train_w, masks,
                                args, sources):
            loss, parts = _step(model, opt, samples, args)
            step += 1
            done += 1
            for k_, v in parts.items():
                sums[k_] = sums.get(k_, 0.0) + v
            if step % 50 == 0:
                log.info("epoch %d step %d loss %.4f %s", epoch + 1, step, loss,
                         " ".join(f"{k_}={v:.4f}" for k_, v in parts.items()))
            if over_budget():
                log.info("time budget of %.1f min reached at step %d", args.max_minutes, step)
                break
        sched.step()
        best = end_epoch(epoch + 1, {k_: v / max(done, 1) for k_, v in sums.items()})
    log.info("done: best val ADE %.4f m", best)
    logging.getLogger().removeHandler(handler)
    handler.close()
    return out / "best.pt"
