"""What every served model is: the contract between the models, ``ssp eval`` and the service.

A model answers a batch of raster windows (:class:`WindowInput`: observed tracks in metres, an
optional scene mask) with one :class:`WindowOutput` per window (positions in metres, a
confidence per step, lost flags, optionally covariances in m^2). :class:`Predictor` is that
contract as a protocol; :class:`StagedPredictor` implements ``predict`` as three stages timed
separately (``rasterise`` -> ``forward`` -> ``decode``: network time and decode time apart, as
openpifpaf does), which the service's batch worker also calls one by one. The models' own
predictors (:mod:`ssp.models.ssp.predictor`, :mod:`ssp.models.social_lstm.predictor`) fill in
the stages; :mod:`ssp.registry` picks one by the manifest's ``kind``.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from ssp.contracts.manifest import Manifest
from ssp.core.calibration import cv_covariance
from ssp.core.geometry import RasterSpec, Window
from ssp.core.tracks import last_two

log = logging.getLogger(__name__)

#: What a prediction can hold per agent and step, in the order answers write them: positions
#: (always computed), a confidence and a 2-D covariance (what :class:`WindowInput` can leave out).
OUTPUTS = ("positions", "confidence", "covariance")
ALL_OUTPUTS = frozenset(OUTPUTS)


@dataclass
class WindowInput:
    """One raster window to predict.

    Attributes:
        window: where the raster sits in the world.
        tracks_m: ``[N, obs_steps, 2]`` observed positions in metres, oldest first, the last
            column is "now"; NaN where a step is missing. Every agent must have a finite last
            position (the decoder chains from it).
        semantics: ``[5, size, size]`` multi-label scene mask aligned with ``window`` or None.
        modes: ``K`` weighted modes per agent asked for (0: none, the plain answer); only for
            predictors with modes (``max_modes``).
        outputs: the :data:`OUTPUTS` asked for (``positions`` always among them); a predictor
            may leave ``confidence`` or ``covariance_m2`` None in the :class:`WindowOutput`
            when they are not asked (and modes are not), and so not compute them.
    """

    window: Window
    tracks_m: np.ndarray
    semantics: np.ndarray | None = None
    modes: int = 0
    outputs: frozenset[str] = ALL_OUTPUTS

    @functools.cached_property
    def tracks_px(self) -> np.ndarray:
        """``[N, T, 2]`` the tracks in the window's raster pixels, computed once (the
        occupancy and the agent read-out's input need no more)."""
        return self.window.world_to_pixel(self.tracks_m)

    @functools.cached_property
    def pixels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tracks_px [N, T, 2], last_px [N, 2], prev_px [N, 2])`` computed once and shared
        by :meth:`FieldPredictor.rasterise` and :meth:`FieldPredictor.decode`."""
        px = self.tracks_px
        last, prev = last_two(px)
        return px, last, prev


@dataclass
class ModeSet:
    """``K`` weighted modes per agent of one window (a mixture of 2-D Gaussians per step).

    Attributes:
        probability: ``[N, K]``, summing to 1 per agent, most probable first.
        positions_m: ``[N, K, pred_steps, 2]`` metres.
        covariance_m2: ``[N, K, pred_steps, 3]`` m^2 as ``(xx, xy, yy)``.
    """

    probability: np.ndarray
    positions_m: np.ndarray
    covariance_m2: np.ndarray


@dataclass
class WindowOutput:
    """Predictions for one window.

    Attributes:
        positions_m: ``[N, pred_steps, 2]`` metres.
        confidence: ``[N, pred_steps]`` in [0, 1], or None when the input did not ask for it.
        lost: ``[N]`` bool: the decoder could not chain the agent (positions are then a
            constant-velocity continuation from where the chain broke).
        lost_step: ``[N]`` int, first step without association, -1 if none.
        covariance_m2: ``[N, pred_steps, 3]`` calibrated 2-D Gaussian of each position as
            ``(xx, xy, yy)`` in m^2, or None for models without uncertainty (and when the input
            asked for neither it nor the confidence).
        modes: the window's :class:`ModeSet` when its input asked for modes, else None.
    """

    positions_m: np.ndarray
    confidence: np.ndarray | None
    lost: np.ndarray
    lost_step: np.ndarray
    covariance_m2: np.ndarray | None = None
    modes: ModeSet | None = None


@dataclass
class BatchOutput:
    """Outputs of one forward batch and the time of each stage in milliseconds."""

    windows: list[WindowOutput]
    timing_ms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Predictor(Protocol):
    """A loaded model as ``ssp eval`` and the service use it (units: metres, seconds)."""

    name: str
    version: str
    obs_steps: int
    pred_steps: int
    step_s: float
    spec: RasterSpec
    manifest: dict[str, Any]
    calibration: dict[str, Any] | None

    def predict(self, items: list[WindowInput]) -> BatchOutput: ...

    def warmup(self, n: int = 2) -> None: ...

    def fallback_covariance(self, tracks_m: np.ndarray) -> np.ndarray | None: ...


class StagedPredictor:
    """What the service and ``ssp eval`` call: ``rasterise`` (inputs of the network),
    ``forward`` (one pass over the batch) and ``decode`` (back to metres), timed separately by
    :meth:`predict`. :class:`FieldPredictor` and
    ``ssp.models.social_lstm.predictor.TrackPredictor`` fill in the
    three stages."""

    # the manifest's ``calibration`` block (:mod:`ssp.core.calibration`), None without uncertainty
    calibration: dict[str, Any] | None = None
    # the most modes per agent a request may ask for (0: a model without modes)
    max_modes: int = 0

    def describe(self, manifest: Manifest | dict[str, Any]) -> None:
        """Take name, version, steps, raster spec and calibration from the (validated)
        manifest; ``self.manifest`` is its whole JSON object, ``self.meta`` the typed view."""
        meta = manifest if isinstance(manifest, Manifest) else Manifest.from_dict(manifest)
        self.meta = meta
        self.manifest = meta.raw
        self.spec = meta.raster
        self.obs_steps = meta.obs_steps
        self.pred_steps = meta.pred_steps
        self.step_s = meta.step_s
        self.name = meta.name
        self.version = meta.version
        self.calibration = meta.calibration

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

    def collate(self, parts: list[tuple[Any, ...]]) -> tuple[Any, ...]:
        """One forward batch's inputs from the ``rasterise`` outputs of its parts (the service's
        batch worker rasterises each request's windows apart, then joins them here). The
        predictor knows its tensors, so it is the one that joins them; this default concatenates
        each tensor along dim 0 (the window, or a packed row, dimension). Predictors whose
        tensors carry another per-window size (e.g. the agent count) override it."""
        if len(parts) == 1:
            return parts[0]
        return tuple(torch.cat([p[k] for p in parts]) for k in range(len(parts[0])))

    def split(self, outputs: tuple[Any, ...], start: int, stop: int) -> tuple[Any, ...]:
        """``forward``'s outputs of windows ``start:stop`` of the batch, what ``decode`` takes for
        those windows; this default slices each output along its first (window) dimension,
        which suits tensors, arrays and per-window lists alike."""
        return tuple(o[start:stop] for o in outputs)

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


def load_torchscript(path: str | Path, kind: str | None = None
                     ) -> tuple[torch.jit.ScriptModule, Manifest]:
    """``model.pt`` (eval mode, on the CPU) and the validated manifest of a model directory,
    or of a ``model.pt`` path with its ``manifest.json`` beside it; ``kind``: the manifest
    must say this kind (:meth:`Manifest.read`).

    Raises:
        FileNotFoundError: no manifest.json or model.pt there.
        ManifestError: the manifest is malformed (names the file and the field).
        ValueError: ``model.pt`` is not a TorchScript archive (names the file).
    """
    p = Path(path)
    model_dir = p if p.is_dir() else p.parent
    pt = model_dir / "model.pt" if p.is_dir() else p
    manifest = Manifest.read(model_dir, kind)
    try:
        module = torch.jit.load(str(pt), map_location="cpu")
    except RuntimeError as e:  # torch names neither the file nor the cause in one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{pt}: not a TorchScript model: {first}") from e
    module.eval()
    return module, manifest
