"""Social-LSTM (Alahi et al., CVPR 2016): the per-agent peer of SSP, trained and served alike.

Model (:class:`SocialLSTM`), one LSTM per agent, weights shared by all agents:

* input at step t: ``ReLU(W_e (x_t - x_{t-1}))`` (embedding of the agent's displacement in
  metres per 0.4 s step) concatenated with ``ReLU(W_a H_t)``, the embedded *social tensor*;
* social tensor ``H_t [G, G, hidden]`` of agent i: the hidden states ``h_{t-1}`` of its
  neighbours summed per cell of a G x G grid centred on agent i (axis-aligned, world axes):
  neighbour j at relative position ``(dx, dy) = x_j - x_i`` falls in column
  ``floor((dx + G c / 2) / c)`` and row ``floor((dy + G c / 2) / c)`` (``c`` = cell side, cells
  half-open ``[lo, lo + c)``), flat index ``row * G + col``; neighbours outside the grid and the
  agent itself are ignored. Default: G = 4 cells of 0.5 m, a 2 m x 2 m neighbourhood, as the
  paper's 4 x 4 grid; ``--grid``/``--cell-m`` change it (the manifest records it).
* the seven observed displacements are fed (steps 1..7), then the model rolls out 12 steps: the
  next displacement is ``d_k = d_{k-1} + W_o h_k`` (a residual over the previous displacement, so
  an untrained network is constant velocity; ``residual=False`` predicts ``W_o h_k`` directly),
  the new position is fed back as the next input and used for the next step's social pooling.

Deterministic variant: the paper predicts a bivariate Gaussian per step and is trained with its
negative log-likelihood; here the network predicts the position itself and is trained with the
mean squared L2 position error over the 12 predicted steps (free-running roll-out, as at test
time). Cost is per agent by construction: the LSTM runs once per agent per step and the pooling
visits every pair of agents of a scene at every step (``O(N^2)`` distance tests, plus one sum
per neighbour inside the grid), which is the point of the comparison with SSP.

Scenes: agents of different scenes (different raster windows of the service, different windows
of a training batch) never pool with each other. The TorchScript I/O contract::

    forward(tracks [N, 8, 2] float32 metres, NaN-free, agents grouped scene by scene,
            counts [S] int64 agents per scene, sum(counts) = N) -> positions [N, 12, 2] float32

:class:`TrackPredictor` wraps the module with :class:`ssp.contracts.predictor.FieldPredictor`'s interface
(``load``, ``predict``, ``warmup``, the stages ``rasterise``/``forward``/``decode`` the service's
batch worker calls, and the attributes ``name, version, step_s, obs_steps, pred_steps, spec,
manifest``). Its "rasterise" packs the windows' tracks (gaps filled by :func:`fill_gaps`, each
window centred on its own centre) and "decode" unpacks and translates back; it has no confidence
(reported as 1.0) and never loses an agent. A model directory is told apart from an SSP one by
``manifest["kind"] == "social-lstm"``.

Training (``ssp train --variant slstm``, :func:`train`) uses the data and conventions of
:mod:`ssp.models.ssp.train`: ``protocol=False`` windows of the split's train files, protocol windows of its
val files for model selection (ADE), ``runs/slstm-<split>/`` with ``train.log``, ``epochNNN.pt``,
``best.pt``, ``last.pt`` (resume) and ``history.json``. Augmentation: a random rotation about
the window's centre and a random mirror. :func:`export` writes ``model.pt`` + ``manifest.json``
(``slstm-<split>`` / ``slstm-all``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import logging
import math
import random
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ssp.contracts.predictor import StagedPredictor, WindowInput, WindowOutput
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec, Window

log = logging.getLogger(__name__)

KIND = "social-lstm"
VARIANT = "slstm"
MANIFEST_VERSION = 1
OBS_STEPS = 8
PRED_STEPS = 12
STEP_S = 0.4


@dataclass(frozen=True)
class SLSTMConfig:
    """Hyper-parameters of :class:`SocialLSTM`.

    Attributes:
        hidden: LSTM hidden size.
        embed: size of each of the two input embeddings (displacement, social tensor).
        grid: social grid side G (cells).
        cell_m: social grid cell side (metres).
        residual: predict the change of displacement (True) or the displacement itself.
        block_agents: pooling works on blocks of whole scenes of up to this many agents (a
            bigger scene is one block); bounds the pairwise tensors of a batch of many scenes.
    """

    hidden: int = 64
    embed: int = 32
    grid: int = 4
    cell_m: float = 0.5
    residual: bool = True
    obs_steps: int = OBS_STEPS
    pred_steps: int = PRED_STEPS
    block_agents: int = 512

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SLSTMConfig:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


class SocialLSTM(nn.Module):
    """Social-LSTM over the agents of one or more scenes (module docstring)."""

    def __init__(self, cfg: SLSTMConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or SLSTMConfig()
        self.cfg = cfg
        self.hidden = int(cfg.hidden)
        self.grid = int(cfg.grid)
        self.cell_m = float(cfg.cell_m)
        self.residual = bool(cfg.residual)
        self.obs_steps = int(cfg.obs_steps)
        self.pred_steps = int(cfg.pred_steps)
        self.block_agents = int(cfg.block_agents)
        self.input_embed = nn.Linear(2, cfg.embed)
        self.social_embed = nn.Linear(cfg.grid * cfg.grid * cfg.hidden, cfg.embed)
        self.cell = nn.LSTMCell(2 * cfg.embed, cfg.hidden)
        self.head = nn.Linear(cfg.hidden, 2)
        if cfg.residual:  # start as constant velocity
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def social_pool(self, pos: torch.Tensor, h: torch.Tensor, scene: torch.Tensor
                    ) -> torch.Tensor:
        """Social tensors of one block of agents.

        Args:
            pos: ``[n, 2]`` positions (metres) at the current step.
            h: ``[n, hidden]`` hidden states of the previous step.
            scene: ``[n]`` int64 scene id of each agent, agents grouped scene by scene (ids
                non-decreasing); only agents of the same scene pool.

        Returns:
            ``[n, G * G * hidden]``: per agent, per grid cell (flat ``row * G + col``), the sum
            of the hidden states of the neighbours in that cell.
        """
        n = pos.shape[0]
        g = self.grid
        half = 0.5 * g * self.cell_m
        px, py = pos[:, 0], pos[:, 1]
        dx = px.unsqueeze(0) - px.unsqueeze(1)  # [i, j] = x_j - x_i
        dy = py.unsqueeze(0) - py.unsqueeze(1)
        valid = (dx >= -half) & (dx < half) & (dy >= -half) & (dy < half)
        if n > 1 and bool(scene[0] != scene[-1]):  # several scenes in this block
            valid = valid & (scene.unsqueeze(0) == scene.unsqueeze(1))
        pairs = valid.nonzero()
        i, j = pairs[:, 0], pairs[:, 1]
        keep = i != j
        i, j = i[keep], j[keep]
        col = torch.floor((dx[i, j] + half) / self.cell_m).to(torch.int64).clamp(0, g - 1)
        row = torch.floor((dy[i, j] + half) / self.cell_m).to(torch.int64).clamp(0, g - 1)
        flat = i * (g * g) + row * g + col
        out = torch.zeros(n * g * g, self.hidden, dtype=h.dtype, device=h.device)
        out = out.index_add(0, flat, h.index_select(0, j))
        return out.view(n, g * g * self.hidden)

    def _blocks(self, counts: list[int]) -> list[tuple[int, int]]:
        """``[start, end)`` agent ranges of whole consecutive scenes, <= block_agents each
        (a single bigger scene is its own block)."""
        out: list[tuple[int, int]] = []
        start = 0
        end = 0
        for c in counts:
            if end > start and end - start + c > self.block_agents:
                out.append((start, end))
                start = end
            end += c
        if end > start:
            out.append((start, end))
        return out

    def _step(self, disp: torch.Tensor, pos: torch.Tensor, h: torch.Tensor, c: torch.Tensor,
              scene: torch.Tensor, blocks: list[tuple[int, int]]
              ) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = [self.social_pool(pos[a:b], h[a:b], scene[a:b]) for a, b in blocks]
        social = pooled[0] if len(pooled) == 1 else torch.cat(pooled, 0)
        x = torch.cat([torch.relu(self.input_embed(disp)),
                       torch.relu(self.social_embed(social))], dim=1)
        h2, c2 = self.cell(x, (h, c))
        return h2, c2

    def forward(self, tracks: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """``tracks [N, obs_steps, 2]`` metres (NaN-free), ``counts [S]`` agents per scene
        -> ``[N, pred_steps, 2]`` predicted positions (metres)."""
        n = tracks.shape[0]
        if n == 0:
            return tracks.new_zeros((0, self.pred_steps, 2))
        count_list: list[int] = counts.tolist()
        blocks = self._blocks(count_list)
        scene = torch.repeat_interleave(
            torch.arange(counts.shape[0], device=tracks.device), counts.to(tracks.device))
        h = tracks.new_zeros((n, self.hidden))
        c = tracks.new_zeros((n, self.hidden))
        disp = tracks[:, 1] - tracks[:, 0]
        for t in range(1, self.obs_steps):
            disp = tracks[:, t] - tracks[:, t - 1]
            h, c = self._step(disp, tracks[:, t], h, c, scene, blocks)
        pos = tracks[:, self.obs_steps - 1]
        outs: list[torch.Tensor] = []
        for k in range(self.pred_steps):
            if self.residual:
                disp = disp + self.head(h)
            else:
                disp = self.head(h)
            pos = pos + disp
            outs.append(pos)
            if k < self.pred_steps - 1:
                h, c = self._step(disp, pos, h, c, scene, blocks)
        return torch.stack(outs, dim=1)


# --- tracks with gaps -------------------------------------------------------------------------

def fill_gaps(tracks: np.ndarray) -> np.ndarray:
    """Fill the missing steps of observed tracks so the LSTM gets a displacement every step.

    Args:
        tracks: ``[N, T, 2]`` metres, NaN where a step is missing; every agent must have a
            finite last step.

    Returns:
        ``[N, T, 2]`` float64 without NaN: gaps between observations linearly interpolated,
        steps before the first observation extrapolated backwards at the velocity of the first
        two observations (a single observation: standing still).

    Raises:
        ValueError: an agent has no finite last step.
    """
    tr = np.array(tracks, dtype=np.float64, copy=True)
    ok = np.isfinite(tr).all(-1)  # [N, T]
    if len(tr) and not ok[:, -1].all():
        raise ValueError("every agent needs a finite last position")
    t = np.arange(tr.shape[1], dtype=np.float64)
    for i in np.nonzero(~ok.all(1))[0]:
        ts = t[ok[i]]
        pts = tr[i, ok[i]]
        for d in range(2):
            tr[i, :, d] = np.interp(t, ts, pts[:, d])
        if len(ts) >= 2:
            early = t < ts[0]
            vel = (pts[1] - pts[0]) / (ts[1] - ts[0])
            tr[i, early] = pts[0] + (t[early] - ts[0])[:, None] * vel
    return tr


# --- the predictor the service and `ssp eval` use ---------------------------------------------

class TrackPredictor(StagedPredictor):
    """A loaded Social-LSTM model with :class:`ssp.contracts.predictor.FieldPredictor`'s interface.

    The service's batch worker calls ``rasterise`` (per job segment; results concatenated along
    dim 0), ``forward`` once per batch, and ``decode`` on slices of what ``forward`` returned
    (one entry per window), so the stages here keep that shape: one row per agent in the
    packed tensors, one list entry per window in ``forward``'s output.

    ``decoder`` is None (Social-LSTM has no field decoder).
    """

    kind = KIND

    def __init__(self, module: torch.jit.ScriptModule, manifest: dict[str, Any]) -> None:
        self.module = module
        self.manifest = manifest
        self.spec = RasterSpec.from_dict(manifest.get("raster", DEFAULT_SPEC.to_dict()))
        self.decoder = None
        self.obs_steps = int(manifest.get("obs_steps", OBS_STEPS))
        self.pred_steps = int(manifest.get("pred_steps", PRED_STEPS))
        self.step_s = float(manifest.get("step_s", STEP_S))
        self.name = str(manifest.get("name", "slstm"))
        self.version = str(manifest.get("version", "0"))

    @classmethod
    def load(cls, path: str | Path) -> TrackPredictor:
        """Load ``model.pt`` + ``manifest.json`` from a model directory (or a model.pt path)."""
        p = Path(path)
        model_dir = p if p.is_dir() else p.parent
        pt = model_dir / "model.pt" if p.is_dir() else p
        manifest = json.loads((model_dir / "manifest.json").read_text())
        if manifest.get("kind") != KIND:
            raise ValueError(f"{model_dir} is not a {KIND} model (kind={manifest.get('kind')!r})")
        module = torch.jit.load(str(pt), map_location="cpu")
        module.eval()
        return cls(module, manifest)

    # -- stages ---------------------------------------------------------------------------

    def rasterise(self, items: list[WindowInput]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pack the windows: ``tracks [M, obs_steps, 2]`` float32 (gaps filled, each window's
        tracks relative to its centre), ``counts [B]`` int64 agents per window, ``observed
        [M]`` int64 finite input steps per agent (informative; the network ignores it)."""
        packed, counts, observed = [], [], []
        for it in items:
            tr = np.asarray(it.tracks_m, dtype=np.float64)
            if tr.ndim != 3 or tr.shape[1:] != (self.obs_steps, 2):
                raise ValueError(f"tracks_m must be [N, {self.obs_steps}, 2], got {tr.shape}")
            packed.append(fill_gaps(tr) - it.window.center)
            counts.append(len(tr))
            observed.append(np.isfinite(tr).all(-1).sum(1))
        tracks = torch.from_numpy(np.concatenate(packed).astype(np.float32))
        return (tracks, torch.tensor(counts, dtype=torch.int64),
                torch.from_numpy(np.concatenate(observed).astype(np.int64)))

    def forward(self, tracks: torch.Tensor, counts: torch.Tensor,
                observed: torch.Tensor | None = None
                ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Network pass over all windows: per window ``[N_i, pred_steps, 2]`` positions
        (relative to the window centre) and ``[N_i, pred_steps]`` confidences (1.0)."""
        with torch.inference_mode():
            pos = self.module(tracks, counts).float().numpy()
        splits = np.cumsum(counts.numpy())[:-1]
        per_window = np.split(pos, splits)
        conf = [np.ones(p.shape[:2], dtype=np.float32) for p in per_window]
        return per_window, conf

    def decode(self, items: list[WindowInput], positions: list[np.ndarray],
               confidence: list[np.ndarray]) -> list[WindowOutput]:
        """Back to world metres; nobody is lost."""
        outs: list[WindowOutput] = []
        for it, p, c in zip(items, positions, confidence, strict=True):
            n = len(p)
            outs.append(WindowOutput(positions_m=p.astype(np.float64) + it.window.center,
                                     confidence=np.asarray(c, dtype=np.float64),
                                     lost=np.zeros(n, dtype=bool),
                                     lost_step=np.full(n, -1, dtype=np.int64)))
        return outs


    def warmup(self, n: int = 2) -> None:
        """A few passes on two walkers (TorchScript profiles on first calls)."""
        w = Window(0.0, 0.0, self.spec)
        k = np.arange(self.obs_steps, dtype=np.float64)[:, None]
        a = w.center + np.array([-1.0, 0.0]) + k * np.array([0.4, 0.0])
        b = w.center + np.array([1.0, 0.3]) - k * np.array([0.4, 0.0])
        item = WindowInput(w, np.stack([a, b]))
        for _ in range(n):
            self.predict([item])


# --- training data ----------------------------------------------------------------------------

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
    """:class:`TrackSample` of a :class:`ssp.data.windows.SceneWindow` (None if nobody is at step 7)."""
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


# --- training ---------------------------------------------------------------------------------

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
    handler = logging.FileHandler(out / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root_log = logging.getLogger()
    root_log.addHandler(handler)
    if root_log.level > logging.INFO or root_log.level == logging.NOTSET:
        root_log.setLevel(logging.INFO)
    try:
        return _train(args, out)
    finally:
        root_log.removeHandler(handler)
        handler.close()


def _train(args: argparse.Namespace, out: Path) -> Path:
    from ssp.data.ethucy import data_dir
    from ssp.models.ssp.train import (
        git_commit,
        load_windows,
        resume_state,
        save_epoch,
        split_files,
        subsample,
    )
    from ssp.training.budget import TimeBudget

    if getattr(args, "bf16", False):
        log.warning("--bf16 is ignored for Social-LSTM (fp32 training)")
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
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
    state_path = out / "last.pt"
    epoch0, step, best, history, elapsed0 = resume_state(
        state_path if args.resume else None, model, opt, sched)
    meta = {
        "split": args.split, "variant": VARIANT, "kind": KIND, "net": cfg.to_dict(),
        "seed": args.seed,
        "command": "ssp " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:])),
        "train_files": split_files(args.split, "train", root),
        "val_files": split_files(args.split, "val", root),
        "git_commit": git_commit(), "lr": args.lr, "batch_size": args.batch_size,
    }
    t_start = time.time() - elapsed0
    budget = TimeBudget(args.max_minutes * 60, t_start)  # every step, validations included
    rng = np.random.default_rng(args.seed + epoch0)
    for epoch in range(epoch0, args.epochs):
        if budget.must_stop():
            log.info("time budget of %.2f min reached", args.max_minutes)
            break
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
            step += 1
            done += 1
            budget.note_step(time.time() - t_step)
            loss_sum += loss.item()
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % 25 == 0:
                log.info("epoch %d step %d loss %.4f", epoch + 1, step, loss.item())
        bar.close()
        if done == 0:
            log.info("time budget of %.2f min reached", args.max_minutes)
            break
        sched.step()
        t_val = time.time()
        val = evaluate_samples(model, val_s)
        budget.note_validation(time.time() - t_val)
        rec = {"epoch": epoch + 1, "step": step, "elapsed_min": (time.time() - t_start) / 60,
               "lr": opt.param_groups[0]["lr"],
               "train": {"mse_m2": loss_sum / max(done, 1)}, "val": val,
               "partial": done < n_batches}
        history.append(rec)
        log.info("epoch %d done: %s", epoch + 1, json.dumps(rec))
        best = save_epoch(out, state_path, model, opt, sched, meta, epoch + 1, step, val, best,
                          history, t_start)
        if done < n_batches:
            break
        rng = np.random.default_rng(args.seed + epoch + 1)
    log.info("done: best val ADE %.4f m", best)
    return out / "best.pt"


# --- export -----------------------------------------------------------------------------------

def is_slstm_checkpoint(path: str | Path) -> bool:
    """True when a training checkpoint was written by :func:`train`."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return ckpt.get("meta", {}).get("variant") == VARIANT


def load_checkpoint(path: str | Path) -> tuple[SocialLSTM, dict[str, Any]]:
    """Rebuild the eager network from a checkpoint; returns (model, checkpoint)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = SocialLSTM(SLSTMConfig.from_dict(ckpt["meta"]["net"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


def default_name(split: str) -> str:
    return f"{VARIANT}-{split}"


def build_manifest(model: SocialLSTM, meta: dict[str, Any], ckpt: dict[str, Any],
                   name: str, version: str, model_sha256: str) -> dict[str, Any]:
    """The manifest of an exported Social-LSTM (same layout as :func:`ssp.models.ssp.export.export`'s)."""
    from ssp.models.ssp.export import training_record

    cfg = model.cfg
    return {
        "manifest_version": MANIFEST_VERSION,
        "kind": KIND,
        "name": name,
        "version": version,
        "variant": VARIANT,
        "uses_semantics": False,
        "obs_steps": cfg.obs_steps,
        "pred_steps": cfg.pred_steps,
        "step_s": STEP_S,
        "units": "metres",
        "raster": DEFAULT_SPEC.to_dict(),
        "social": {"grid": cfg.grid, "cell_m": cfg.cell_m,
                   "neighbourhood_m": cfg.grid * cfg.cell_m, "pooling": "sum of h_{t-1}",
                   "scene": "agents of one raster window"},
        "confidence": "not modelled: 1.0 for every step",
        "net": cfg.to_dict(),
        "params": sum(p.numel() for p in model.parameters()),
        "split": meta["split"],
        "training": training_record(
            meta, ckpt, loss="mean squared L2 position error over the 12 predicted steps"),
        "model_sha256": model_sha256,
        "io": {"inputs": {"tracks": [None, cfg.obs_steps, 2], "counts": [None]},
               "outputs": {"positions": [None, cfg.pred_steps, 2]}},
    }


def export(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
           version: str | None = None, evaluate_metrics: bool = True) -> dict[str, Any]:
    """Script the network, write ``model.pt`` and ``manifest.json``; returns the manifest.

    Metrics (``evaluate_metrics``) are measured as for SSP by :func:`ssp.models.ssp.export.measure_metrics`
    (``ssp eval --method model`` on the split's test files, val files for ``all``), which needs
    :func:`ssp.contracts.predictor.load_predictor`.
    """
    model, ckpt = load_checkpoint(checkpoint)
    meta = ckpt["meta"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scripted = torch.jit.script(model)
    pt = out / "model.pt"
    scripted.save(str(pt))
    manifest = build_manifest(model, meta, ckpt, name or default_name(meta["split"]),
                              version or dt.date.today().strftime("%Y.%m.%d"),
                              hashlib.sha256(pt.read_bytes()).hexdigest())
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if evaluate_metrics:
        from ssp.models.ssp.export import measure_metrics

        manifest["metrics"] = measure_metrics(out, meta["split"])
        (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    log.info("exported %s to %s", manifest["name"], out)
    return manifest
