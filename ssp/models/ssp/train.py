"""Training: `ssp train --split S --variant V ...`.

Samples are scene windows of 20 listed frames with *every* agent visible in them (not only those
present in all 20 frames, see :func:`ssp.data.windows.windows_for_file` with ``protocol=False``),
placed in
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
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ssp.core.geometry import DEFAULT_SPEC, dihedral_array, dihedral_pixels
from ssp.core.tracks import last_two
from ssp.data.ethucy import data_dir, view_window
from ssp.data.windows import SceneWindow, load_windows
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, encode_targets
from ssp.models.ssp.network import NetConfig, SSPNet
from ssp.models.ssp.predictor import observed_fields
from ssp.models.ssp.raster import rasterize
from ssp.training.budget import TimeBudget
from ssp.training.loop import Run, base_meta, fit, run_log, seed_everything, subsample

log = logging.getLogger(__name__)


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
    return {"split": args.split, "variant": args.variant, "net": cfg.to_dict(),
            **base_meta(args, root), "traj_weight": args.traj_weight,
            "vector_weight": vector_weight, "conf_weight": args.conf_weight,
            "residual": args.residual,
            "fields": {"localization": LOCALIZATION.to_dict(),
                       "association": ASSOCIATION.to_dict()}}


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
    with run_log(out):
        return _train(args, out)


def _train(args: argparse.Namespace, out: Path) -> Path:
    seed_everything(args.seed, args.threads)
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
    run = Run(out, model, opt, sched, run_meta(args, cfg, root, vector_weight), args.seed,
              args.epochs, args.max_minutes).start(args.resume)

    def epoch_fn(epoch: int, rng: np.random.Generator, step: int
                 ) -> tuple[dict[str, float], int, int]:
        return run_epoch(model, opt, train_w, masks, rng, args, vector_weight, run.budget,
                         epoch, step)

    # Epoch 0: the untrained network is the constant-velocity prior in field space; it takes
    # part in model selection, so training only replaces it when val improves.
    return fit(run, epoch_fn, lambda: evaluate_checkpoint_model(model, val_w, masks),
               validate_untrained=True)


