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

:class:`TrackPredictor` wraps the module with :class:`ssp.models.ssp.predictor.FieldPredictor`'s
interface
(``load``, ``predict``, ``warmup``, the stages ``rasterise``/``forward``/``decode`` the service's
batch worker calls, and the attributes ``name, version, step_s, obs_steps, pred_steps, spec,
manifest``). Its "rasterise" packs the windows' tracks (gaps filled by :func:`fill_gaps`, each
window centred on its own centre) and "decode" unpacks and translates back; it has no confidence
(reported as 1.0) and never loses an agent. A model directory is told apart from an SSP one by
``manifest["kind"] == "social-lstm"``.

Training (``ssp train --variant slstm``, :func:`train`) uses the data and conventions of
:mod:`ssp.models.ssp.train`: ``protocol=False`` windows of the split's train files, protocol
windows of its
val files for model selection (ADE), ``runs/slstm-<split>/`` with ``train.log``, ``epochNNN.pt``,
``best.pt``, ``last.pt`` (resume) and ``history.json``. Augmentation: a random rotation about
the window's centre and a random mirror. :func:`export` writes ``model.pt`` + ``manifest.json``
(``slstm-<split>`` / ``slstm-all``).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp.core.constants import OBS_STEPS, PRED_STEPS

log = logging.getLogger(__name__)

KIND = "social-lstm"
VARIANT = "slstm"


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


# --- training data ----------------------------------------------------------------------------


# --- training ---------------------------------------------------------------------------------


# --- export -----------------------------------------------------------------------------------


