"""Training: `ssp train --split S --variant V ...`.

Samples are scene windows of 20 listed frames with *every* agent visible in them (not only those
present in all 20 frames, see :func:`ssp.data.windows.windows_for_file` with ``protocol=False``), placed in
their view's fixed raster window. Inputs: the 8 observed occupancy maps of everyone visible, the
view's semantic mask (zeros if none), and ``L_obs`` (localization field of the agents observed at
the last step). Targets: ``L_t``/``A_t`` of the agents observed at the last step (the ones the
decoder chains), for as long as they stay listed.

Augmentation: a random element of the square's symmetry group (flips and quarter turns about the
window centre), applied to the tracks before rasterising and to the semantic mask as an array, so
maps, fields and semantics stay consistent (tested in tests/test_augmentation.py).

Loss (MSE on the fields, paper IV.B), per field type:
``(sum_cells (p - p*)^2 + sum_{p*=1} |offset - offset*|^2) / n_positive``.
Every cell's confidence error weighs the same (the paper's MSE); dividing by the number of positive
cells only sets the scale. Offsets are only defined where ``p* = 1`` and are masked elsewhere.
(Averaging confidence errors separately over positive and empty cells, tried first, makes false
positives nearly free: after 600 steps a trained model had ~8 peaks per agent at the last step and
decoded worse than its own initialisation; measured, see README.)
The vector term is weighted by ``--vector-weight``, and ``--traj-weight`` adds
:func:`trajectory_loss`: the distance (cells) between each target agent's ground truth and its
position followed through its own association vectors (:func:`chain_positions`, the decoder's
read-out with ``gate_px`` 0, differentiable). The runs in ``model_store/`` use vector weight 0
and trajectory weight 2 (with the motion head the vectors are exact functions of the positions).

Model selection: validation ADE (metres, protocol windows of the split's val files, decoded with the
real decoder, constant-velocity fallback for lost agents), evaluated before training (epoch 0, the
untrained network) and after every epoch.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ssp.contracts.predictor import last_two, observed_fields
from ssp.core.geometry import DEFAULT_SPEC, dihedral_array, dihedral_pixels
from ssp.data.ethucy import SPLITS, data_dir, view_window
from ssp.data.windows import SceneWindow, windows_for_split
from ssp.models.ssp.fields import encode_targets
from ssp.models.ssp.network import VARIANTS, NetConfig, SSPNet
from ssp.models.ssp.raster import rasterize
from ssp.training.budget import TimeBudget

log = logging.getLogger(__name__)

TRAIN_SPLITS = (*SPLITS, "all")


def split_files(split: str, part: str, root: Path | None = None) -> list[str]:
    """Files of a split part; ``all`` = union over the five splits' own recordings' train/val.

    For ``all`` (the production model) every recording's ``_train`` files are used for training
    and its ``_val`` files for selection.
    """
    from ssp.data.ethucy import load_splits

    splits = load_splits(root)
    if split != "all":
        return list(splits[split][part])
    files: set[str] = set()
    for s in SPLITS:
        files.update(splits[s][part])
    return sorted(files)


def load_windows(split: str, part: str, root: Path | None, protocol: bool) -> list[SceneWindow]:
    if split != "all":
        return windows_for_split(split, part, root=root, protocol=protocol)
    from ssp.data.windows import windows_for_file

    out: list[SceneWindow] = []
    for f in split_files(split, part, root):
        out.extend(windows_for_file(f, root=root, protocol=protocol))
    return out


def view_masks(uses_semantics: bool) -> dict[str, np.ndarray]:
    """Per-view semantic masks ``[5, 256, 256]`` uint8 from the scene bundles (if any)."""
    if not uses_semantics:
        return {}
    try:
        from ssp.data.semantics import load_view_mask
    except ImportError:
        log.warning("ssp.data.semantics not available: training I4 with empty semantic maps")
        return {}
    out = {}
    for v in ("eth", "hotel", "zara", "students"):
        m = load_view_mask(v)
        if m is not None:
            out[v] = np.asarray(m, dtype=np.uint8)
    log.info("semantic masks for views: %s", sorted(out))
    return out


@dataclass
class Sample:
    occupancy: np.ndarray  # [8, 256, 256] uint8
    semantics: np.ndarray  # [5, 256, 256] uint8
    l_obs: np.ndarray  # [5, 64, 64] float32
    loc: np.ndarray  # [12, 3, 64, 64] float32
    assoc: np.ndarray  # [12, 5, 64, 64] float32
    start: np.ndarray | None = None  # [N, 2] last observed positions (cells) of the targets
    future: np.ndarray | None = None  # [N, 12, 2] their future positions (cells, NaN = absent)


def make_sample(w: SceneWindow, masks: dict[str, np.ndarray], k: int = 0, flip: bool = False,
                obs_steps: int = 8, targets: bool = True) -> Sample:
    """Rasterise one window (optionally under a square symmetry ``k`` quarter turns, ``flip``);
    without ``targets`` only the network's inputs are filled (``loc``/``assoc`` are empty)."""
    spec = DEFAULT_SPEC
    win = view_window(w.view)
    px = win.world_to_pixel(w.tracks)  # [M, 20, 2]
    if k or flip:
        px = dihedral_pixels(px, k, flip, spec.size)
    occ = rasterize(px[:, :obs_steps], spec)
    last = px[:, obs_steps - 1]
    chained = np.isfinite(last).all(-1)
    cells = px[chained] / spec.field_stride
    l_obs = observed_fields(*last_two(px[chained][:, :obs_steps]), spec.field_stride,
                            spec.field_size)
    if targets:
        loc, assoc = encode_targets(cells[:, obs_steps - 1], cells[:, obs_steps:],
                                    spec.field_size)
    else:
        loc = assoc = np.zeros((0,), np.float32)
    sem = masks.get(w.view)
    if sem is None:
        sem = np.zeros((5, spec.size, spec.size), np.uint8)
    elif k or flip:
        sem = dihedral_array(sem, k, flip)
    return Sample(occ, sem, l_obs, loc, assoc, cells[:, obs_steps - 1].astype(np.float32),
                  cells[:, obs_steps:].astype(np.float32))


def collate(samples: list[Sample]) -> tuple[torch.Tensor, ...]:
    occ = torch.from_numpy(np.stack([s.occupancy for s in samples])).float()
    sem = torch.from_numpy(np.stack([s.semantics for s in samples])).float()
    lobs = torch.from_numpy(np.stack([s.l_obs for s in samples]))
    loc = torch.from_numpy(np.stack([s.loc for s in samples]))
    assoc = torch.from_numpy(np.stack([s.assoc for s in samples]))
    return occ, sem, lobs, loc, assoc


def collate_tracks(samples: list[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The target agents of a batch, flattened: (sample index ``[A]``, last observed position
    ``[A, 2]``, future ``[A, T, 2]``; cells, NaN = absent)."""
    bidx = np.concatenate([np.full(len(s.start), i) for i, s in enumerate(samples)])
    start = np.concatenate([s.start for s in samples])
    fut = np.concatenate([s.future for s in samples])
    return torch.from_numpy(bidx).long(), torch.from_numpy(start), torch.from_numpy(fut)


def chain_positions(assoc: torch.Tensor, bidx: torch.Tensor, start: torch.Tensor
                    ) -> torch.Tensor:
    """Follow each agent through the association fields, differentiably: at step t its t vector
    is read at its base cell ``floor(P_{t-1})`` (a cell of its own diamond in ``L_{t-1}``), and
    ``P_t`` = that cell's centre + the vector (the decoder's read-out with ``gate_px = 0``).

    Args:
        assoc: ``[B, T, 5, g, g]``; bidx: ``[A]`` sample of each agent; start: ``[A, 2]`` cells.

    Returns:
        ``[A, T, 2]`` positions (cells); gradients flow into the vectors read.
    """
    b, t_steps, _, g, _ = assoc.shape
    flat = assoc[:, :, 2:4].reshape(b, t_steps, 2, g * g)
    q = start
    out: list[torch.Tensor] = []
    for t in range(t_steps):
        base = torch.floor(q.detach()).clamp(0, g - 1)
        idx = (base[:, 1] * g + base[:, 0]).long()
        q = base + 0.5 + flat[bidx, t, :, idx]
        out.append(q)
    return torch.stack(out, dim=1)


def trajectory_loss(assoc: torch.Tensor, bidx: torch.Tensor, start: torch.Tensor,
                    future: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance (cells) between :func:`chain_positions` and the ground truth
    over every present (agent, step): the ADE of the decoder's read-out."""
    if len(bidx) == 0:
        return assoc.sum() * 0.0
    pred = chain_positions(assoc, bidx, start)
    ok = torch.isfinite(future).all(-1)
    d = torch.linalg.vector_norm(pred - torch.nan_to_num(future), dim=-1)
    return (d * ok).sum() / ok.sum().clamp(min=1)


def field_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``pred, target [B, T, C, g, g]`` with p last -> (confidence loss, offset loss)."""
    p, pt = pred[:, :, -1], target[:, :, -1]
    pos = pt > 0.5
    n_pos = pos.sum().clamp(min=1)
    # plain per-cell MSE (every cell weighs the same), scaled by 1 / positives
    lp = ((p - pt) ** 2).sum() / n_pos
    off = ((pred[:, :, :-1] - target[:, :, :-1]) ** 2).sum(2)
    lo = (off * pos).sum() / n_pos
    return lp, lo


def loss_fn(loc: torch.Tensor, assoc: torch.Tensor, loc_t: torch.Tensor, assoc_t: torch.Tensor,
            tracks: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
            traj_weight: float = 0.0, vector_weight: float = 1.0, conf_weight: float = 1.0
            ) -> tuple[torch.Tensor, dict[str, float]]:
    """Field MSE (confidences over all cells weighted by ``conf_weight``, vectors over positive
    cells weighted by ``vector_weight``, both per positive cell) plus ``traj_weight`` x
    :func:`trajectory_loss`."""
    lp, lo = field_loss(loc, loc_t)
    ap, ao = field_loss(assoc, assoc_t)
    total = conf_weight * (lp + ap) + vector_weight * (lo + ao)
    parts = {"loc_p": lp.item(), "loc_off": lo.item(), "assoc_p": ap.item(),
             "assoc_off": ao.item()}
    if traj_weight and tracks is not None:
        tr = trajectory_loss(assoc, *tracks)
        total = total + traj_weight * tr
        parts["traj"] = tr.item()
    return total, parts


def git_commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True,
                                       cwd=Path(__file__).parent, stderr=subprocess.DEVNULL
                                       ).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def evaluate_checkpoint_model(model: SSPNet, windows: list[SceneWindow],
                              masks: dict[str, np.ndarray], batch: int = 20,
                              cfg: Any = None) -> dict[str, float]:
    """Validation ADE/FDE (metres) of an eager model on protocol windows, decoded for real."""
    return evaluate_decoders(model, windows, masks, [cfg], batch)[0]


@dataclass
class DecodedWindow:
    """One validation window decoded with one decoder config (:func:`decode_windows`); rows are
    the window's scored agents.

    Attributes:
        cfg: index of the decoder config.
        pred: ``[E, 12, 2]`` decoded positions (metres; the decoder's own continuation where it
            lost an agent).
        cv: ``[E, 12, 2]`` constant velocity; gt: ``[E, 12, 2]`` ground truth.
        lost_step: ``[E]`` first step without association, -1 if chained through.
        confidence: ``[E, 12]``.
    """

    cfg: int
    pred: np.ndarray
    cv: np.ndarray
    gt: np.ndarray
    lost_step: np.ndarray
    confidence: np.ndarray


def decode_windows(model: SSPNet, windows: list[SceneWindow], masks: dict[str, np.ndarray],
                   cfgs: list[Any], batch: int = 20) -> Iterator[DecodedWindow]:
    """One eager forward pass per batch of windows, each window decoded with every config of
    ``cfgs`` (None = defaults). Every agent observed at the last step is decoded, as the
    service and ``ssp eval --method model`` do (agents compete for peaks); the scored ones
    come back."""
    from ssp.core.baselines import constant_velocity
    from ssp.models.ssp.decoder import DecoderConfig, decode

    cfgs = [c or DecoderConfig() for c in cfgs]
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for i in range(0, len(windows), batch):
                chunk = windows[i:i + batch]
                samples = [make_sample(w, masks, targets=False) for w in chunk]
                occ, sem, lobs, _, _ = collate(samples)
                loc, assoc = model(occ, sem, lobs)
                loc_np, assoc_np = loc.float().numpy(), assoc.float().numpy()
                for j, w in enumerate(chunk):
                    win = view_window(w.view)
                    sel = np.isfinite(w.tracks[:, 7]).all(-1)
                    ev = w.eval_mask[sel]
                    last, prev = last_two(win.world_to_pixel(w.tracks[sel, :8]))
                    cv = constant_velocity(w.tracks[sel, :8])[ev]
                    gt = w.tracks[sel][ev, 8:]
                    for k, cfg in enumerate(cfgs):
                        res = decode(loc_np[j], assoc_np[j], last, prev, DEFAULT_SPEC, cfg)
                        yield DecodedWindow(k, win.pixel_to_world(res.positions_px)[ev], cv,
                                            gt, res.lost_step[ev], res.confidence[ev])
    finally:
        model.train(was_training)


def evaluate_decoders(model: SSPNet, windows: list[SceneWindow], masks: dict[str, np.ndarray],
                      cfgs: list[Any], batch: int = 20) -> list[dict[str, float]]:
    """:func:`evaluate_checkpoint_model` for several decoder configs (None = defaults) from one
    forward pass per batch (:func:`decode_windows`): ADE/FDE in metres, ``lost`` share (those
    get constant velocity)."""
    sums = np.zeros((len(cfgs), 3))  # ade, fde, lost
    n = 0
    for d in decode_windows(model, windows, masks, cfgs, batch):
        is_lost = d.lost_step >= 0
        pred = np.where(is_lost[:, None, None], d.cv, d.pred)
        err = np.linalg.norm(pred - d.gt, axis=-1)
        sums[d.cfg] += (err.mean(1).sum(), err[:, -1].sum(), is_lost.sum())
        if d.cfg == 0:
            n += len(d.gt)
    n = max(n, 1)
    return [{"ade": float(a / n), "fde": float(f / n), "lost": float(lo / n), "agents": n}
            for a, f, lo in sums]


def subsample(windows: list[Any], n: int, seed: int = 0) -> list[Any]:
    """A fixed random subset of ``n`` windows in their original order (all if ``n`` is 0)."""
    if not n or len(windows) <= n:
        return windows
    rng = np.random.default_rng(seed)
    return [windows[i] for i in sorted(rng.choice(len(windows), n, replace=False))]


def resume_state(state_path: Path | None, model: torch.nn.Module, opt: torch.optim.Optimizer,
                 sched: Any) -> tuple[int, int, float, list[dict[str, Any]], float]:
    """Restore ``last.pt`` (model, optimiser, scheduler, RNG states) written by
    :func:`save_epoch`; returns ``(epoch, step, best, history, elapsed_s)``, or a fresh start
    when ``state_path`` is None or missing."""
    if state_path is None or not state_path.exists():
        return 0, 0, math.inf, [], 0.0
    st = torch.load(state_path, map_location="cpu", weights_only=False)
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    sched.load_state_dict(st["sched"])
    random.setstate(st["py_rng"])
    np.random.set_state(st["np_rng"])
    torch.set_rng_state(st["torch_rng"])
    log.info("resumed from %s at epoch %d step %d (best val ADE %.4f)", state_path, st["epoch"],
             st["step"], st["best"])
    return st["epoch"], st["step"], st["best"], st["history"], st.get("elapsed_s", 0.0)


def save_epoch(out: Path, state_path: Path, model: torch.nn.Module,
               opt: torch.optim.Optimizer, sched: Any, meta: dict[str, Any], epoch: int,
               step: int, val: dict[str, float], best: float, history: list[dict[str, Any]],
               t_start: float) -> float:
    """End-of-epoch bookkeeping shared by every trainer: ``epochNNN.pt``, ``best.pt`` when the
    validation ADE improved, ``last.pt`` with optimiser / scheduler / RNG state for
    ``--resume``, and ``history.json``. Returns the best validation ADE so far."""
    ckpt = {"model": model.state_dict(), "meta": meta, "epoch": epoch, "val": val}
    torch.save(ckpt, out / f"epoch{epoch:03d}.pt")
    if val["ade"] < best:
        best = val["ade"]
        torch.save(ckpt, out / "best.pt")
        log.info("new best val ADE %.4f m", best)
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                "sched": sched.state_dict(), "epoch": epoch, "step": step, "best": best,
                "history": history, "elapsed_s": time.time() - t_start,
                "py_rng": random.getstate(), "np_rng": np.random.get_state(),
                "torch_rng": torch.get_rng_state()}, state_path)
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return best


def train_step(model: SSPNet, opt: torch.optim.Optimizer, samples: list[Sample],
               args: argparse.Namespace, vector_weight: float, autocast: bool
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """One optimiser step on a batch of samples; returns the loss and its parts."""
    occ, sem, lobs, loc_t, assoc_t = collate(samples)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        loc, assoc = model(occ, sem, lobs)
    loss, parts = loss_fn(loc.float(), assoc.float(), loc_t, assoc_t, collate_tracks(samples),
                          args.traj_weight, vector_weight, args.conf_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    return loss, parts


def run_meta(args: argparse.Namespace, cfg: NetConfig, root: Path, vector_weight: float
             ) -> dict[str, Any]:
    """The ``meta`` block of every checkpoint: how to rebuild and reproduce the run."""
    return {
        "split": args.split, "variant": args.variant, "net": cfg.to_dict(), "seed": args.seed,
        "command": "ssp " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
        "train_files": split_files(args.split, "train", root),
        "val_files": split_files(args.split, "val", root),
        "git_commit": git_commit(), "lr": args.lr, "batch_size": args.batch_size,
        "traj_weight": args.traj_weight, "vector_weight": vector_weight,
        "conf_weight": args.conf_weight, "residual": args.residual,
    }


def run_epoch(model: SSPNet, opt: torch.optim.Optimizer, train_w: list[SceneWindow],
              masks: dict[str, np.ndarray], rng: np.random.Generator, args: argparse.Namespace,
              vector_weight: float, budget: TimeBudget, epoch: int, step: int
              ) -> tuple[dict[str, float], int, int]:
    """One epoch of training steps (``args.epoch_windows`` windows, all if 0), stopped early
    when the time budget would not hold another step and the validation after it.

    Returns ``(sums of the loss parts, steps done, steps the full epoch has)``; ``step`` is the
    run's step count before the epoch (for the log).
    """
    model.train()
    order = rng.permutation(len(train_w))
    if args.epoch_windows:
        order = order[: args.epoch_windows]
    n_batches = len(order) // args.batch_size
    bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{args.epochs}", file=sys.stderr,
               mininterval=10, disable=args.no_progress)
    sums: dict[str, float] = {}
    done = 0
    for bi in bar:
        if budget.must_stop():  # within the epoch too: the budget includes validation
            break
        t_step = time.time()
        idx = order[bi * args.batch_size:(bi + 1) * args.batch_size]
        samples = [make_sample(train_w[i], masks, k=int(rng.integers(4)),
                               flip=bool(rng.integers(2))) for i in idx]
        loss, parts = train_step(model, opt, samples, args, vector_weight, args.bf16)
        done += 1
        budget.note_step(time.time() - t_step)
        for k_, v in parts.items():
            sums[k_] = sums.get(k_, 0.0) + v
        bar.set_postfix(loss=f"{loss.item():.4f}")
        if (step + done) % 25 == 0:
            log.info("epoch %d step %d loss %.4f %s", epoch + 1, step + done, loss.item(),
                     " ".join(f"{k_}={v:.4f}" for k_, v in parts.items()))
    bar.close()
    return sums, done, n_batches


def train(args: argparse.Namespace) -> Path:
    """Run (or resume) a training run; returns the path of the best checkpoint."""
    out = Path(args.out or f"runs/{args.variant}-{args.split}")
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
    cfg = NetConfig(variant=args.variant, enc_channels=args.channels, dec_channels=args.channels,
                    residual=args.residual)
    model = SSPNet(cfg)
    vector_weight = (args.vector_weight if args.vector_weight is not None
                     else (0.0 if args.residual == "motion" else 1.0))
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=args.lr_step, gamma=args.lr_gamma)
    masks = view_masks(args.variant == "i4")
    train_w = load_windows(args.split, "train", root, protocol=False)
    val_w = load_windows(args.split, "val", root, protocol=True)
    val_w = subsample(val_w, args.val_windows)
    log.info("split %s: %d train windows, %d val windows; variant %s; %d params", args.split,
             len(train_w), len(val_w), args.variant, sum(p.numel() for p in model.parameters()))
    state_path = out / "last.pt"
    epoch0, step, best, history, elapsed0 = resume_state(
        state_path if args.resume else None, model, opt, sched)
    meta = run_meta(args, cfg, root, vector_weight)
    t_start = time.time() - elapsed0
    budget = TimeBudget(args.max_minutes * 60, t_start)

    def end_epoch(epoch: int, train_parts: dict[str, float], partial: bool = False) -> float:
        """Validate, record, log and checkpoint; returns the best validation ADE so far."""
        t_val = time.time()
        val = evaluate_checkpoint_model(model, val_w, masks)
        budget.note_validation(time.time() - t_val)
        rec = {"epoch": epoch, "step": step, "elapsed_min": (time.time() - t_start) / 60,
               "lr": opt.param_groups[0]["lr"], "train": train_parts, "val": val,
               "partial": partial}
        history.append(rec)
        log.info("epoch %d%s done: %s", epoch, " (untrained)" if epoch == 0 else "",
                 json.dumps(rec))
        return save_epoch(out, state_path, model, opt, sched, meta, epoch, step, val, best,
                          history, t_start)

    if not history:
        # Epoch 0: the untrained network is the constant-velocity prior in field space; it
        # takes part in model selection, so training only replaces it when val improves.
        best = end_epoch(0, {})
    rng = np.random.default_rng(args.seed + epoch0)
    for epoch in range(epoch0, args.epochs):
        if budget.must_stop():
            log.info("time budget of %.2f min reached", args.max_minutes)
            break
        sums, done, n_batches = run_epoch(model, opt, train_w, masks, rng, args, vector_weight,
                                          budget, epoch, step)
        step += done
        partial = done < n_batches
        if partial and done == 0:
            log.info("time budget of %.2f min reached before epoch %d", args.max_minutes,
                     epoch + 1)
            break
        sched.step()
        best = end_epoch(epoch + 1, {k_: v / max(done, 1) for k_, v in sums.items()}, partial)
        if partial:
            log.info("time budget of %.2f min reached after %d of %d steps of epoch %d "
                     "(validated and checkpointed as epoch %d)", args.max_minutes, done,
                     n_batches, epoch + 1, epoch + 1)
            break
        rng = np.random.default_rng(args.seed + epoch + 1)
    log.info("done: best val ADE %.4f m", best)
    return out / "best.pt"


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "readout", "fields") == "agent":
        from ssp.models.ssp.train_readout import train_readout  # imports this module: load lazily

        train_readout(args)
        return 0
    if args.variant == "slstm":
        from ssp.models.social_lstm.model import train as train_slstm

        train_slstm(args)
        return 0
    train(args)
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("train", help="train an SSP network on a leave-one-out split or 'all'")
    p.add_argument("--split", required=True, choices=TRAIN_SPLITS)
    p.add_argument("--variant", default="i3", choices=(*VARIANTS, "slstm"),
                   help="SSP network variant, or slstm (the Social-LSTM peer, ssp.models.social_lstm.model)")
    p.add_argument("--out", default=None, help="run directory (default runs/<variant>-<split>)")
    p.add_argument("--data", default=None, help="ETH/UCY directory (default: SSP_DATA)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--epoch-windows", type=int, default=0,
                   help="windows drawn per epoch (0 = all train windows)")
    p.add_argument("--val-windows", type=int, default=300,
                   help="validation windows used for model selection (0 = all)")
    p.add_argument("--max-minutes", type=float, default=0.0,
                   help="wall-clock budget of the whole run, validations included (0 = none): "
                        "checked before every step, a partial last epoch is validated and "
                        "checkpointed")
    p.add_argument("--batch-size", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--lr-step", type=int, default=4, help="epochs between lr decays")
    p.add_argument("--lr-gamma", type=float, default=0.5)
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--traj-weight", type=float, default=2.0,
                   help="weight of the trajectory loss (ADE of the differentiable association "
                        "read-out, cells) added to the field MSE; 0 = fields only")
    p.add_argument("--vector-weight", type=float, default=None,
                   help="weight of the field vectors' MSE (default: 0 with the motion head, "
                        "whose vectors follow from the positions, 1 with --residual field)")
    p.add_argument("--conf-weight", type=float, default=1.0,
                   help="weight of the confidences' MSE; 0 keeps them at the prior's (the "
                        "motion head then learns velocity changes from the trajectory loss "
                        "only; every shipped I3 model used 0)")
    p.add_argument("--residual", default="motion", choices=("motion", "field"),
                   help="what the head predicts over the constant-velocity prior: each agent's "
                        "velocity change + confidences (motion), or all field channels (field)")
    p.add_argument("--readout", default="fields", choices=("fields", "agent"),
                   help="fields: the paper's future-motion decoder (fields decoded into tracks); "
                        "agent: per-agent read-out of the dense features (ssp.models.ssp.readout)")
    p.add_argument("--nll-weight", type=float, default=0.1,
                   help="agent read-out: weight of the covariances' Gaussian NLL")
    p.add_argument("--scale-aug", type=float, default=0.0,
                   help="agent read-out: scale each training window about its centre by a "
                        "random factor in [1 - x, 1 + x] (speeds and distances alike)")
    p.add_argument("--no-context", action="store_true",
                   help="agent read-out without dense features (the agent-only ablation)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=int(os.environ.get("SSP_THREADS", "2")))
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward pass")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    from ssp.models.social_lstm.model import add_slstm_arguments

    add_slstm_arguments(p)
    p.set_defaults(func=_run)
