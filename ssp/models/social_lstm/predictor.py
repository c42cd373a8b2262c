"""The served Social-LSTM: :class:`TrackPredictor`, a
:class:`ssp.contracts.predictor.StagedPredictor`
over the TorchScript module of :mod:`ssp.models.social_lstm.model` (I/O contract there).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.contracts.manifest import Manifest
from ssp.contracts.predictor import StagedPredictor, WindowInput, WindowOutput, load_torchscript
from ssp.core.geometry import Window
from ssp.models.social_lstm.model import KIND, fill_gaps

log = logging.getLogger(__name__)

class TrackPredictor(StagedPredictor):
    """A loaded Social-LSTM model with :class:`ssp.models.ssp.predictor.FieldPredictor`'s interface.

    The service's batch worker calls ``rasterise`` (per job segment; results concatenated along
    dim 0), ``forward`` once per batch, and ``decode`` on slices of what ``forward`` returned
    (one entry per window), so the stages here keep that shape: one row per agent in the
    packed tensors, one list entry per window in ``forward``'s output.

    ``decoder`` is None (Social-LSTM has no field decoder).
    """

    kind = KIND

    def __init__(self, module: torch.jit.ScriptModule, manifest: Manifest | dict[str, Any]
                 ) -> None:
        self.module = module
        self.describe(manifest)
        self.decoder = None

    @classmethod
    def load(cls, path: str | Path) -> TrackPredictor:
        """Load ``model.pt`` + ``manifest.json`` from a model directory (or a model.pt path)."""
        return cls(*load_torchscript(path, KIND))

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
