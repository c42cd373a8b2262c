"""Inference core shared by `ssp eval --method model` and the HTTP service.

A model directory holds ``model.pt`` (TorchScript) and ``manifest.json``. The TorchScript module's
contract (what :mod:`ssp.models.ssp.network` exports):

    forward(occupancy [B, 8, 256, 256] float32 in {0, 1},
            semantics [B, 5, 256, 256] float32 in {0, 1} (zeros = no scene map),
            l_obs     [B, 5, 64, 64]  float32: the localization field of the last observation
                                      (dx, dy, p) and the owning agent's last displacement per
                                      step (vx, vy, cells) in the same cells)
        -> (loc [B, 12, 3, 64, 64], assoc [B, 12, 5, 64, 64]) float32

:class:`FieldPredictor` runs rasterise -> forward -> decode for a batch of windows and reports the
time of each stage separately (network time and decode time, as openpifpaf does).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ssp.core.calibration import cv_covariance
from ssp.core.geometry import Window
from ssp.core.tracks import last_two

log = logging.getLogger(__name__)



@dataclass
class WindowInput:
    """One raster window to predict.

    Attributes:
        window: where the raster sits in the world.
        tracks_m: ``[N, obs_steps, 2]`` observed positions in metres, oldest first, the last
            column is "now"; NaN where a step is missing. Every agent must have a finite last
            position (the decoder chains from it).
        semantics: ``[5, size, size]`` multi-label scene mask aligned with ``window`` or None.
    """

    window: Window
    tracks_m: np.ndarray
    semantics: np.ndarray | None = None

    @functools.cached_property
    def pixels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tracks_px [N, T, 2], last_px [N, 2], prev_px [N, 2])`` computed once and shared
        by :meth:`FieldPredictor.rasterise` and :meth:`FieldPredictor.decode`."""
        px = self.window.world_to_pixel(self.tracks_m)
        last, prev = last_two(px)
        return px, last, prev


@dataclass
class WindowOutput:
    """Predictions for one window.

    Attributes:
        positions_m: ``[N, pred_steps, 2]`` metres.
        confidence: ``[N, pred_steps]`` in [0, 1].
        lost: ``[N]`` bool: the decoder could not chain the agent (positions are then a
            constant-velocity continuation from where the chain broke).
        lost_step: ``[N]`` int, first step without association, -1 if none.
        covariance_m2: ``[N, pred_steps, 3]`` calibrated 2-D Gaussian of each position as
            ``(xx, xy, yy)`` in m^2, or None for models without uncertainty.
    """

    positions_m: np.ndarray
    confidence: np.ndarray
    lost: np.ndarray
    lost_step: np.ndarray
    covariance_m2: np.ndarray | None = None


@dataclass
class BatchOutput:
    """Outputs of one forward batch and the time of each stage in milliseconds."""

    windows: list[WindowOutput]
    timing_ms: dict[str, float] = field(default_factory=dict)


class StagedPredictor:
    """What the service and ``ssp eval`` call: ``rasterise`` (inputs of the network),
    ``forward`` (one pass over the batch) and ``decode`` (back to metres), timed separately by
    :meth:`predict`. :class:`FieldPredictor` and ``ssp.models.social_lstm.model.TrackPredictor`` fill in the
    three stages."""

    # the manifest's ``calibration`` block (:mod:`ssp.core.calibration`), None without uncertainty
    calibration: dict[str, Any] | None = None

    def fallback_covariance(self, tracks_m: np.ndarray) -> np.ndarray | None:
        """``[N, pred_steps, 3]`` m^2: the calibrated constant-velocity covariance for agents
        ``tracks_m [N, T, 2]`` answered by a fallback, or None without calibration."""
        if not self.calibration or "cv" not in self.calibration:
            return None
        return cv_covariance(tracks_m, self.calibration["cv"], self.pred_steps)

    def rasterise(self, items: list[WindowInput]) -> Any:
        raise NotImplementedError

    def forward(self, *inputs: Any) -> Any:
        raise NotImplementedError

    def decode(self, items: list[WindowInput], *outputs: Any) -> list[WindowOutput]:
        raise NotImplementedError

    def predict(self, items: list[WindowInput]) -> BatchOutput:
        """rasterise -> forward -> decode for a batch of windows (one forward pass)."""
        if not items:
            return BatchOutput([], {"rasterise": 0.0, "forward": 0.0, "decode": 0.0})
        t0 = time.perf_counter()
        inputs = self.rasterise(items)
        t1 = time.perf_counter()
        outputs = self.forward(*inputs)
        t2 = time.perf_counter()
        outs = self.decode(items, *outputs)
        t3 = time.perf_counter()
        return BatchOutput(outs, {"rasterise": (t1 - t0) * 1e3, "forward": (t2 - t1) * 1e3,
                                  "decode": (t3 - t2) * 1e3})


