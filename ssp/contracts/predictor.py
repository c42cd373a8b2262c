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
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.core.calibration import apply_power, cv_covariance, within_radius
from ssp.core.geometry import RasterSpec, Window
from ssp.models.ssp.decoder import STATUS_LOST, DecoderConfig, decode
from ssp.models.ssp.fields import encode_observation
from ssp.models.ssp.raster import rasterize

log = logging.getLogger(__name__)

N_SEMANTIC_CLASSES = 5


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


def last_two(tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Last observed position and the one observed before it, per agent.

    Args:
        tracks: ``[N, T, 2]`` with NaN gaps.

    Returns:
        ``(last [N, 2], prev [N, 2])``; ``prev`` is NaN when there is only one observation.
        ``prev`` is divided back to a one-step displacement when the previous observation is
        several steps earlier, so ``last - prev`` is always a per-step velocity.
    """
    n, t_steps, _ = tracks.shape
    ok = np.isfinite(tracks).all(-1)
    idx = np.arange(t_steps)[None, :]
    last_i = np.where(ok, idx, -1).max(1)
    masked = np.where(ok & (idx < last_i[:, None]), idx, -1)
    prev_i = masked.max(1)
    ar = np.arange(n)
    last = np.where((last_i >= 0)[:, None], tracks[ar, np.maximum(last_i, 0)], np.nan)
    prev_raw = np.where((prev_i >= 0)[:, None], tracks[ar, np.maximum(prev_i, 0)], np.nan)
    gap = np.maximum(last_i - prev_i, 1)[:, None]
    prev = last - (last - prev_raw) / gap
    return last, prev


def observed_fields(last_px: np.ndarray, prev_px: np.ndarray, stride: int, grid: int
                    ) -> np.ndarray:
    """``[5, g, g]`` ``l_obs`` input from :func:`last_two`'s ``last_px``, ``prev_px`` ``[N, 2]``:
    the localization field of the last observation and each agent's last displacement per step
    in its cells (:func:`ssp.models.ssp.fields.encode_observation`; 0 for agents with one observation)."""
    vel = np.where(np.isfinite(prev_px).all(-1, keepdims=True), last_px - prev_px, 0.0)
    return encode_observation(last_px / stride, vel / stride, grid)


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


class TorchScriptPredictor(StagedPredictor):
    """A loaded TorchScript model with its manifest: raster spec, steps, name, calibration."""

    def __init__(self, module: torch.jit.ScriptModule, manifest: dict[str, Any]) -> None:
        self.module = module
        self.manifest = manifest
        self.spec = RasterSpec.from_dict(manifest["raster"])
        self.obs_steps = int(manifest.get("obs_steps", 8))
        self.pred_steps = int(manifest.get("pred_steps", 12))
        self.step_s = float(manifest.get("step_s", 0.4))
        self.name = str(manifest.get("name", "ssp"))
        self.version = str(manifest.get("version", "0"))
        self.calibration = manifest.get("calibration")

    @classmethod
    def load(cls, path: str | Path) -> TorchScriptPredictor:
        """Load ``model.pt`` + ``manifest.json`` from a model directory (or a model.pt path)."""
        p = Path(path)
        model_dir = p if p.is_dir() else p.parent
        pt = model_dir / "model.pt" if p.is_dir() else p
        manifest = json.loads((model_dir / "manifest.json").read_text())
        module = torch.jit.load(str(pt), map_location="cpu")
        module.eval()
        return cls(module, manifest)

    def warmup(self, n: int = 2) -> None:
        """Run a few forward passes on an empty window (TorchScript profiles on first calls)."""
        w = Window(0.0, 0.0, self.spec)
        item = WindowInput(w, np.full((1, self.obs_steps, 2), self.spec.extent_m / 2))
        for _ in range(n):
            self.predict([item])

    def occupancy(self, items: list[WindowInput]) -> tuple[np.ndarray, np.ndarray]:
        """``occupancy [B, T, S, S]`` and ``semantics [B, 5, S, S]`` float32 of a batch."""
        b, s = len(items), self.spec.size
        occ = np.zeros((b, self.obs_steps, s, s), dtype=np.float32)
        sem = np.zeros((b, N_SEMANTIC_CLASSES, s, s), dtype=np.float32)
        for i, it in enumerate(items):
            occ[i] = rasterize(it.pixels[0], self.spec)
            if it.semantics is not None:
                sem[i] = it.semantics
        return occ, sem


class FieldPredictor(TorchScriptPredictor):
    """An SSP model with the paper's field read-out: decoder thresholds from the manifest."""

    def __init__(self, module: torch.jit.ScriptModule, manifest: dict[str, Any]) -> None:
        super().__init__(module, manifest)
        self.decoder = DecoderConfig.from_dict(manifest.get("decoder", {}))

    # -- stages ---------------------------------------------------------------------------

    def rasterise(self, items: list[WindowInput]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inputs of the network: ``occupancy [B,8,S,S]``, ``semantics [B,5,S,S]``,
        ``l_obs [B,5,g,g]`` (float32 tensors)."""
        b, g = len(items), self.spec.field_size
        occ, sem = self.occupancy(items)
        lobs = np.zeros((b, 5, g, g), dtype=np.float32)
        for i, it in enumerate(items):
            _, last, prev = it.pixels
            lobs[i] = observed_fields(last, prev, self.spec.field_stride, g)
        return torch.from_numpy(occ), torch.from_numpy(sem), torch.from_numpy(lobs)

    def forward(self, occ: torch.Tensor, sem: torch.Tensor, lobs: torch.Tensor
                ) -> tuple[np.ndarray, np.ndarray]:
        """Network pass: ``(loc [B,12,3,g,g], assoc [B,12,5,g,g])`` as numpy float32."""
        with torch.inference_mode():
            loc, assoc = self.module(occ, sem, lobs)
        return loc.float().numpy(), assoc.float().numpy()

    def decode(self, items: list[WindowInput], loc: np.ndarray, assoc: np.ndarray
               ) -> list[WindowOutput]:
        outs: list[WindowOutput] = []
        for i, it in enumerate(items):
            _, last, prev = it.pixels
            res = decode(loc[i], assoc[i], last, prev, self.spec, self.decoder)
            outs.append(WindowOutput(
                positions_m=it.window.pixel_to_world(res.positions_px),
                confidence=res.confidence,
                lost=res.status == STATUS_LOST,
                lost_step=res.lost_step,
            ))
        return outs


class ReadoutPredictor(TorchScriptPredictor):
    """An SSP model with the agent read-out (:mod:`ssp.models.ssp.readout`): positions and calibrated
    covariances per agent, no field decoding. TorchScript contract:

        forward(occupancy [B, 8, S, S], semantics [B, 5, S, S],
                tracks [B, N, 8, 2] raster pixels, NaN = missing, padding rows all NaN)
            -> (positions [B, N, 12, 2] px, covariance [B, N, 12, 3] px^2 as (xx, xy, yy))

    ``confidence`` is :func:`ssp.core.calibration.within_radius` of the calibrated covariance: the
    probability that the agent is within 0.5 m of the returned position at that step.
    """

    def rasterise(self, items: list[WindowInput]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        occ, sem = self.occupancy(items)
        n = max(1, max(len(it.tracks_m) for it in items))
        tracks = np.full((len(items), n, self.obs_steps, 2), np.nan, dtype=np.float32)
        for i, it in enumerate(items):
            tracks[i, :len(it.tracks_m)] = it.pixels[0]
        return torch.from_numpy(occ), torch.from_numpy(sem), torch.from_numpy(tracks)

    def forward(self, occ: torch.Tensor, sem: torch.Tensor, tracks: torch.Tensor
                ) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            pos, cov = self.module(occ, sem, tracks)
        return pos.double().numpy(), cov.double().numpy()

    def decode(self, items: list[WindowInput], pos: np.ndarray, cov: np.ndarray
               ) -> list[WindowOutput]:
        params = (self.calibration or {}).get("model_power")
        res2 = self.spec.resolution ** 2
        outs: list[WindowOutput] = []
        for i, it in enumerate(items):
            n = len(it.tracks_m)
            c = apply_power(cov[i, :n] * res2, params)
            outs.append(WindowOutput(
                positions_m=it.window.pixel_to_world(pos[i, :n]),
                confidence=within_radius(c),
                lost=np.zeros(n, bool), lost_step=np.full(n, -1, np.int64), covariance_m2=c))
        return outs


def load_predictor(path: str | Path) -> Any:
    """Load a model directory (or its model.pt) with the predictor its manifest asks for.

    ``manifest["kind"]``: absent or ``"ssp"`` -> :class:`FieldPredictor`, or
    :class:`ReadoutPredictor` when ``manifest["readout"]`` is ``"agent"``; ``"social-lstm"`` ->
    :class:`ssp.models.social_lstm.model.TrackPredictor` (same ``load/predict/warmup`` interface and
    attributes).

    Raises:
        FileNotFoundError: no manifest.json or model.pt at ``path``.
        ValueError: unknown kind.
    """
    p = Path(path)
    model_dir = p if p.is_dir() or not p.exists() else p.parent
    if not (model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"no model at {model_dir} (expected manifest.json and model.pt "
                                "there; a model store holds one such directory per model)")
    pt = model_dir / "model.pt" if p.is_dir() else p
    if not pt.is_file():
        raise FileNotFoundError(f"{model_dir} has a manifest.json but no {pt.name}")
    manifest = json.loads((model_dir / "manifest.json").read_text())
    kind = manifest.get("kind") or "ssp"
    if kind == "ssp" and manifest.get("readout") == "agent":
        return ReadoutPredictor.load(path)
    if kind == "ssp":
        return FieldPredictor.load(path)
    if kind == "social-lstm":
        from ssp.models.social_lstm.model import TrackPredictor  # imports this module: load lazily

        return TrackPredictor.load(path)
    raise ValueError(f"{model_dir}: unknown model kind {kind!r} (expected 'ssp' or "
                     "'social-lstm')")
