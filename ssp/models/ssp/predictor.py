"""The SSP TorchScript models behind the service and ``ssp eval --method model``.

A model directory holds ``model.pt`` (TorchScript) and ``manifest.json``. The TorchScript module's
contract (what :mod:`ssp.models.ssp.network` exports):

    forward(occupancy [B, 8, 256, 256] float32 in {0, 1},
            semantics [B, 5, 256, 256] float32 in {0, 1} (zeros = no scene map),
            l_obs     [B, 5, 64, 64]  float32: the localization field of the last observation
                                      (dx, dy, p) and the owning agent's last displacement per
                                      step (vx, vy, cells) in the same cells)
        -> (loc [B, 12, 3, 64, 64], assoc [B, 12, 5, 64, 64]) float32

:class:`FieldPredictor` runs rasterise -> forward -> decode for a batch of windows and reports the
time of each stage separately (network time and decode time, as openpifpaf does);
:class:`ReadoutPredictor` is the agent read-out (positions and covariances per agent).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.contracts.manifest import Manifest, ManifestError
from ssp.contracts.predictor import StagedPredictor, WindowInput, WindowOutput, load_torchscript
from ssp.core.calibration import calibration_block, model_covariance, within_radius
from ssp.core.constants import N_CLASSES
from ssp.core.geometry import Window
from ssp.models.ssp.decoder import STATUS_LOST, DecoderConfig, decode
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, FieldMeta, encode_observation
from ssp.models.ssp.raster import rasterize

_UNCERTAINTY = frozenset({"confidence", "covariance"})  # what the covariance is needed for

log = logging.getLogger(__name__)


def observed_fields(last_px: np.ndarray, prev_px: np.ndarray, stride: int, grid: int,
                    meta: FieldMeta = LOCALIZATION) -> np.ndarray:
    """``[5, g, g]`` ``l_obs`` input from :func:`last_two`'s ``last_px``, ``prev_px`` ``[N, 2]``:
    the localization field of the last observation and each agent's last displacement per step
    in its cells (:func:`ssp.models.ssp.fields.encode_observation`; 0 for agents with one
    observation)."""
    vel = np.where(np.isfinite(prev_px).all(-1, keepdims=True), last_px - prev_px, 0.0)
    return encode_observation(last_px / stride, vel / stride, grid, meta)


def field_metas(manifest: Manifest) -> tuple[FieldMeta, FieldMeta]:
    """``(localization, association)`` metas of the manifest's ``fields`` block (the defaults
    when it has none); their stride must be the raster's field stride.

    Raises:
        ManifestError: a malformed ``fields`` block, or a stride other than the raster's.
    """
    block = manifest.fields or {}
    out = []
    for key, default in (("localization", LOCALIZATION), ("association", ASSOCIATION)):
        try:
            meta = FieldMeta.from_dict(block[key]) if key in block else default
        except (KeyError, TypeError, ValueError) as e:
            raise ManifestError(manifest.source, f"fields.{key}", f"not a field meta: {e}"
                                ) from None
        if meta.stride != manifest.raster.field_stride:
            raise ManifestError(manifest.source, f"fields.{key}.stride",
                                f"{meta.stride} px per cell, the raster has "
                                f"{manifest.raster.field_stride}")
        out.append(meta)
    return out[0], out[1]


def pad_agents(tracks: list[torch.Tensor]) -> torch.Tensor:
    """``[sum B_i, max N_i, T, 2]`` from per-part ``[B_i, N_i, T, 2]`` tracks: each padded with
    all-NaN agent rows (the read-out's "no agent") and concatenated along the window dim."""
    n = max(t.shape[1] for t in tracks)
    out = torch.full((sum(t.shape[0] for t in tracks), n, *tracks[0].shape[2:]), float("nan"),
                     dtype=tracks[0].dtype)
    b = 0
    for t in tracks:
        out[b:b + t.shape[0], :t.shape[1]] = t
        b += t.shape[0]
    return out


class TorchScriptPredictor(StagedPredictor):
    """A loaded TorchScript model with its manifest: raster spec, steps, name, calibration."""

    def __init__(self, module: torch.jit.ScriptModule, manifest: Manifest | dict[str, Any]
                 ) -> None:
        self.module = module
        self.describe(manifest)

    @classmethod
    def load(cls, path: str | Path) -> TorchScriptPredictor:
        """Load ``model.pt`` + ``manifest.json`` from a model directory (or a model.pt path)."""
        return cls(*load_torchscript(path))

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
        sem = np.zeros((b, N_CLASSES, s, s), dtype=np.float32)
        for i, it in enumerate(items):
            occ[i] = rasterize(it.tracks_px, self.spec)
            if it.semantics is not None:
                sem[i] = it.semantics
        return occ, sem


class FieldPredictor(TorchScriptPredictor):
    """An SSP model with the paper's field read-out: decoder thresholds from the manifest."""

    def __init__(self, module: torch.jit.ScriptModule, manifest: Manifest | dict[str, Any]
                 ) -> None:
        super().__init__(module, manifest)
        self.decoder = DecoderConfig.from_dict(self.meta.decoder or {})
        self.loc_meta, self.assoc_meta = field_metas(self.meta)

    # -- stages ---------------------------------------------------------------------------

    def rasterise(self, items: list[WindowInput]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inputs of the network: ``occupancy [B,8,S,S]``, ``semantics [B,5,S,S]``,
        ``l_obs [B,5,g,g]`` (float32 tensors)."""
        b, g = len(items), self.spec.field_size
        occ, sem = self.occupancy(items)
        lobs = np.zeros((b, self.loc_meta.n_channels + 2, g, g), dtype=np.float32)
        for i, it in enumerate(items):
            _, last, prev = it.pixels
            lobs[i] = observed_fields(last, prev, self.spec.field_stride, g, self.loc_meta)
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
            res = decode(loc[i], assoc[i], last, prev, self.spec, self.decoder, self.assoc_meta,
                         self.loc_meta)
            outs.append(WindowOutput(
                positions_m=it.window.pixel_to_world(res.positions_px),
                confidence=res.confidence,
                lost=res.status == STATUS_LOST,
                lost_step=res.lost_step,
            ))
        return outs


class ReadoutPredictor(TorchScriptPredictor):
    """An SSP model with the agent read-out (:mod:`ssp.models.ssp.readout`): positions and
    calibrated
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
            tracks[i, :len(it.tracks_m)] = it.tracks_px
        return torch.from_numpy(occ), torch.from_numpy(sem), torch.from_numpy(tracks)

    def collate(self, parts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Join parts of a batch whose windows hold different crowds: occupancy and semantics
        along the window dimension, ``tracks [B_i, N_i, T, 2]`` padded to the largest ``N`` with
        all-NaN rows (the network's padding, which no agent reads; ``decode`` keeps each
        window's first ``len(tracks_m)`` agents)."""
        if len(parts) == 1:
            return parts[0]
        return (torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]),
                pad_agents([p[2] for p in parts]))

    def forward(self, occ: torch.Tensor, sem: torch.Tensor, tracks: torch.Tensor
                ) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            pos, cov = self.module(occ, sem, tracks)
        return pos.double().numpy(), cov.double().numpy()

    def decode(self, items: list[WindowInput], pos: np.ndarray, cov: np.ndarray
               ) -> list[WindowOutput]:
        block = calibration_block(self.calibration)
        res2 = self.spec.resolution ** 2
        outs: list[WindowOutput] = []
        for i, it in enumerate(items):
            n = len(it.tracks_m)
            # the calibrated covariance only when it, the confidence or modes are asked for
            c = conf = None
            if it.modes or not it.outputs.isdisjoint(_UNCERTAINTY):
                c = model_covariance(cov[i, :n] * res2, it.tracks_m, block)
                if it.modes or "confidence" in it.outputs:
                    conf = within_radius(c)
            outs.append(WindowOutput(
                positions_m=it.window.pixel_to_world(pos[i, :n]), confidence=conf,
                lost=np.zeros(n, bool), lost_step=np.full(n, -1, np.int64), covariance_m2=c))
        return outs


def load_ssp_model(path: str | Path) -> FieldPredictor | ReadoutPredictor:
    """An SSP model directory (or its model.pt) as the predictor its manifest asks for:
    :class:`ReadoutPredictor` with ``readout: agent``, else :class:`FieldPredictor` (with a
    ``modes`` block, :func:`ssp.models.ssp.modes_predictor.load_ssp_predictor` makes the
    former a :class:`ssp.models.ssp.modes_predictor.ModesPredictor`)."""
    module, meta = load_torchscript(path)
    if meta.readout == "agent":
        return ReadoutPredictor(module, meta)
    return FieldPredictor(module, meta)
