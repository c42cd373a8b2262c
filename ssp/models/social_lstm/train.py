"""Social-LSTM training (``ssp train --variant slstm``) on the loop of :mod:`ssp.training.loop`.

``protocol=False`` windows of the split's train files, protocol windows of its val files for
model selection (ADE), ``runs/slstm-<split>/``; augmentation: a random rotation about the
window's centre and a random mirror; loss: mean squared L2 position error over the 12 steps.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ssp.core.constants import OBS_STEPS
from ssp.data.ethucy import data_dir
from ssp.data.windows import load_windows
from ssp.models.social_lstm.model import KIND, VARIANT, SLSTMConfig, SocialLSTM, fill_gaps
from ssp.training.budget import TimeBudget
from ssp.training.loop import Run, base_meta, fit, run_log, seed_everything, subsample

log = logging.getLogger(__name__)

@dataclass
class TrackSample:
    """The agents of one window that have a last observation (the ones the model predicts).

    Attributes:
        obs: ``[n, 8, 2]`` float32 metres relative to ``centre``, gaps filled.
        fut: ``[n, 12, 2]`` float32 metres relative to ``centre``, NaN where not listed.
        eval_rows: ``[n]`` bool, protocol agents (scored in evaluation).
        centre: ``[2]`` float64, the window's centre in world metres.
    """

    obs: np.ndarray
    fut: np.ndarray
    eval_rows: np.ndarray
    centre: np.ndarray


def make_track_sample(w: Any, obs_steps: int = OBS_STEPS) -> TrackSample | None:
    """:class:`TrackSample` of a :class:`ssp.data.windows.SceneWindow` (None if nobody is at step
    7)."""
    chained = np.isfinite(w.tracks[:, obs_steps - 1]).all(-1)
    if not chained.any():
        return None
    tr = w.tracks[chained]
    centre = np.nanmean(tr[:, obs_steps - 1], axis=0)
    obs = fill_gaps(tr[:, :obs_steps]) - centre
    fut = tr[:, obs_steps:] - centre
    return TrackSample(obs.astype(np.float32), fut.astype(np.float32), w.eval_mask[chained],
                       centre)


def augment(s: TrackSample, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation about the window centre and a random mirror of ``(obs, fut)``."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], np.float32)
    if rng.integers(2):
        rot = rot @ np.diag([-1.0, 1.0]).astype(np.float32)
    return s.obs @ rot.T, s.fut @ rot.T


def collate_tracks(pairs: list[tuple[np.ndarray, np.ndarray]]
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[(obs [n,8,2], fut [n,12,2])]`` -> ``(tracks [N,8,2], counts [S], fut [N,12,2])``."""
    obs = torch.from_numpy(np.concatenate([p[0] for p in pairs]).astype(np.float32))
    fut = torch.from_numpy(np.concatenate([p[1] for p in pairs]).astype(np.float32))
    counts = torch.tensor([len(p[0]) for p in pairs], dtype=torch.int64)
    return obs, counts, fut


def position_loss(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """Mean squared L2 error (m^2) over the listed future steps; ``pred, fut [N, 12, 2]``,
    ``fut`` NaN where the agent is not listed."""
    ok = torch.isfinite(fut).all(-1)  # [N, 12]
    err = ((pred - torch.nan_to_num(fut)) ** 2).sum(-1)
    return (err * ok).sum() / ok.sum().clamp(min=1)


def evaluate_samples(model: nn.Module, samples: list[TrackSample], batch: int = 64
                     ) -> dict[str, float]:
    """ADE/FDE (metres) of the protocol agents of ``samples`` (eager or scripted model)."""
    ade_sum = fde_sum = 0.0
    n = 0
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for i in range(0, len(samples), batch):
            chunk = samples[i:i + batch]
            obs, counts, fut = collate_tracks([(s.obs, s.fut) for s in chunk])
            pred = model(obs, counts).numpy()
            ev = np.concatenate([s.eval_rows for s in chunk])
            err = np.linalg.norm(pred[ev] - fut.numpy()[ev], axis=-1)
            ade_sum += float(err.mean(1).sum())
            fde_sum += float(err[:, -1].sum())
            n += int(ev.sum())
    model.train(was_training)
    n = max(n, 1)
    return {"ade": ade_sum / n, "fde": fde_sum / n, "agents": n}


def _samples(windows: list[Any]) -> list[TrackSample]:
    out = [make_track_sample(w) for w in windows]
    return [s for s in out if s is not None]


def config_from_args(args: argparse.Namespace) -> SLSTMConfig:
    d = SLSTMConfig()
    return SLSTMConfig(hidden=int(getattr(args, "hidden", None) or d.hidden),
                       embed=int(getattr(args, "embed", None) or d.embed),
                       grid=int(getattr(args, "grid", None) or d.grid),
                       cell_m=float(getattr(args, "cell_m", None) or d.cell_m),
                       residual=not bool(getattr(args, "no_residual", False)))


def add_slstm_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the Social-LSTM variant (``ssp train --variant slstm``)."""
    d = SLSTMConfig()
    g = p.add_argument_group("Social-LSTM (--variant slstm)")
    g.add_argument("--hidden", type=int, default=d.hidden, help="LSTM hidden size")
    g.add_argument("--embed", type=int, default=d.embed, help="input embedding size")
    g.add_argument("--grid", type=int, default=d.grid, help="social grid side (cells)")
    g.add_argument("--cell-m", type=float, default=d.cell_m, help="social grid cell (m)")
    g.add_argument("--no-residual", action="store_true",
                   help="predict displacements directly instead of their change")


def train(args: argparse.Namespace) -> Path:
    """Run (or resume) a Social-LSTM training run (``ssp train --variant slstm``); returns the
    path of the best checkpoint. Uses the options of ``ssp train`` (split, out, data, epochs,
    epoch_windows, val_windows, max_minutes, batch_size, lr, lr_step, lr_gamma, seed, threads,
    resume, no_progress) and :func:`add_slstm_arguments`'; ``--channels``/``--bf16`` are
    ignored."""
    out = Path(args.out or f"runs/{VARIANT}-{args.split}")
    out.mkdir(parents=True, exist_ok=True)
    with run_log(out):
        return _train(args, out)


def run_epoch(model: SocialLSTM, opt: torch.optim.Optimizer, train_s: list[TrackSample],
              rng: np.random.Generator, args: argparse.Namespace, budget: TimeBudget,
              epoch: int, step: int) -> tuple[dict[str, float], int, int]:
    """One epoch of training steps (``args.epoch_windows`` samples, all if 0), stopped early
    when the time budget would not hold another step and the validation after it; returns
    ``({"mse_m2": sum of the losses}, steps done, steps the full epoch has)``."""
    model.train()
    order = rng.permutation(len(train_s))
    if args.epoch_windows:
        order = order[: args.epoch_windows]
    n_batches = len(order) // args.batch_size
    bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{args.epochs}", file=sys.stderr,
               mininterval=10, disable=args.no_progress)
    loss_sum = 0.0
    done = 0
    for bi in bar:
        if budget.must_stop():
            break
        t_step = time.time()
        idx = order[bi * args.batch_size:(bi + 1) * args.batch_size]
        obs, counts, fut = collate_tracks([augment(train_s[i], rng) for i in idx])
        loss = position_loss(model(obs, counts), fut)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        done += 1
        budget.note_step(time.time() - t_step)
        loss_sum += loss.item()
        bar.set_postfix(loss=f"{loss.item():.4f}")
        if (step + done) % 25 == 0:
            log.info("epoch %d step %d loss %.4f", epoch + 1, step + done, loss.item())
    bar.close()
    return {"mse_m2": loss_sum}, done, n_batches


def _train(args: argparse.Namespace, out: Path) -> Path:
    if getattr(args, "bf16", False):
        log.warning("--bf16 is ignored for Social-LSTM (fp32 training)")
    seed_everything(args.seed, args.threads)
    root = data_dir(args.data)
    cfg = config_from_args(args)
    model = SocialLSTM(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=args.lr_step, gamma=args.lr_gamma)
    train_s = _samples(load_windows(args.split, "train", root, protocol=False))
    val_w = load_windows(args.split, "val", root, protocol=True)
    val_w = subsample(val_w, args.val_windows)
    val_s = _samples(val_w)
    log.info("split %s: %d train windows, %d val windows; variant %s; %d params", args.split,
             len(train_s), len(val_s), VARIANT, sum(p.numel() for p in model.parameters()))
    meta = {"split": args.split, "variant": VARIANT, "kind": KIND, "net": cfg.to_dict(),
            **base_meta(args, root)}
    run = Run(out, model, opt, sched, meta, args.seed, args.epochs,
              args.max_minutes).start(args.resume)

    def epoch_fn(epoch: int, rng: np.random.Generator, step: int
                 ) -> tuple[dict[str, float], int, int]:
        return run_epoch(model, opt, train_s, rng, args, run.budget, epoch, step)

    return fit(run, epoch_fn, lambda: evaluate_samples(model, val_s))
