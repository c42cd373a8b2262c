"""The agent read-out with modes (:class:`ssp.models.ssp.modes.ModesNet`) as the service and
``ssp eval`` run it.

A manifest with a ``modes`` block (``readout: agent``) loads as :class:`ModesPredictor`: a
:class:`ssp.models.ssp.predictor.ReadoutPredictor` whose batches run the plain ``forward`` when
no window asks for modes (the same call, the same outputs, the same cost as a model without
modes), and ``forward_modes`` once for the whole batch when any does, with ``K`` the largest any
window of the batch asked for and the calibration of the manifest (temperature, per-step variance
factors) applied in torch. A window that asked for fewer modes keeps the first ones (the top
``k`` of the top ``K`` are the top ``k``), their probabilities those of ``k`` modes (each ``K``
has its own temperature, :func:`ssp.evaluation.multimodal.retemper`).

The fallback agents' modes (:meth:`ModesPredictor.fallback_modes`) are the calibrated
constant-velocity scale mixture of :mod:`ssp.core.mixture`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.contracts.manifest import Manifest
from ssp.contracts.predictor import ModeSet, WindowInput, WindowOutput
from ssp.core.geometry import Window
from ssp.core.mixture import cv_modes
from ssp.evaluation.multimodal import retemper
from ssp.models.ssp.predictor import FieldPredictor, ReadoutPredictor, load_ssp_model


class ModesPredictor(ReadoutPredictor):
    """:class:`ReadoutPredictor` plus ``K`` weighted modes per agent on request (module
    docstring). ``raw=True`` ignores the manifest's mode calibration (temperature 1, factors 1:
    what the calibration is fitted on)."""

    def __init__(self, module: torch.jit.ScriptModule, manifest: Manifest | dict[str, Any],
                 raw: bool = False) -> None:
        super().__init__(module, manifest)
        block = self.manifest["modes"]
        self.max_modes = int(block["components"])
        cal = {} if raw else (block.get("calibration") or {})
        self.temperature = float(cal.get("temperature", 1.0))
        # the temperature of K modes at K - 1 (one per K; older blocks: the one for all)
        self.temperatures = [float(t) for t in cal.get("temperatures",
                                                        [self.temperature] * self.max_modes)]
        self.scales = torch.tensor(cal.get("scales", [1.0] * self.pred_steps),
                                   dtype=torch.float32)
        self.cv_modes_block = block.get("cv_modes")

    def warmup(self, n: int = 2) -> None:
        """The plain forward's warm-up, then ``forward_modes``' (TorchScript profiles each
        method on its first calls)."""
        super().warmup(n)
        w = Window(0.0, 0.0, self.spec)
        item = WindowInput(w, np.full((1, self.obs_steps, 2), self.spec.extent_m / 2),
                           modes=self.max_modes)
        for _ in range(n):
            self.predict([item])

    def rasterise(self, items: list[WindowInput]) -> tuple[Any, ...]:
        inputs = super().rasterise(items)
        k = max(it.modes for it in items)
        return (*inputs, k) if k else inputs

    def collate(self, parts: list[tuple[Any, ...]]) -> tuple[Any, ...]:
        k = max(p[3] if len(p) > 3 else 0 for p in parts)
        joined = super().collate([p[:3] for p in parts])
        return (*joined, k) if k else joined

    def forward(self, occ: torch.Tensor, sem: torch.Tensor, tracks: torch.Tensor, k: int = 0
                ) -> tuple[np.ndarray, ...]:
        if not k:
            return super().forward(occ, sem, tracks)
        k = min(int(k), self.max_modes)
        with torch.inference_mode():
            pos, cov, prob, mpos, mcov = self.module.forward_modes(
                occ, sem, tracks, k, self.temperatures[k - 1], self.scales)
        return (pos.double().numpy(), cov.double().numpy(), prob.double().numpy(),
                mpos.numpy(), mcov.numpy())

    def decode(self, items: list[WindowInput], pos: np.ndarray, cov: np.ndarray,
               *modes: np.ndarray) -> list[WindowOutput]:
        outs = super().decode(items, pos, cov)
        if not modes:
            return outs
        prob, mpos, mcov = modes
        for i, (it, out) in enumerate(zip(items, outs, strict=True)):
            k = min(it.modes, prob.shape[-1])
            if not k:
                continue
            n = len(it.tracks_m)
            p = prob[i, :n, :k]
            big = prob.shape[-1]
            if k < big:  # the first k of the batch's K, with the temperature of k modes
                p = retemper(p, self.temperatures[big - 1], self.temperatures[k - 1], k)
            # covariances: float32 m^2 from the module, floored there
            out.modes = ModeSet(p, it.window.pixel_to_world(mpos[i, :n, :k]), mcov[i, :n, :k])
        return outs

    def fallback_modes(self, positions_m: np.ndarray, cov_m2: np.ndarray, k: int) -> ModeSet:
        """``k`` modes of fallback agents from their positions ``[N, T, 2]`` and calibrated
        constant-velocity covariance ``[N, T, 3]`` (:func:`ssp.core.mixture.cv_modes`; ``k``
        copies of the Gaussian at ``1 / k`` when the manifest has no ``cv_modes`` block)."""
        block = self.cv_modes_block or {"factors": [1.0] * k, "weights": [1.0 / k] * k}
        prob, pos, cov = cv_modes(positions_m, cov_m2, block, k)
        return ModeSet(prob, pos, cov)


def load_ssp_predictor(path: str | Path) -> FieldPredictor | ReadoutPredictor:
    """:func:`ssp.models.ssp.predictor.load_ssp_model`, with a read-out model whose manifest has
    a ``modes`` block as :class:`ModesPredictor` (the registry's loader of kind ``ssp``)."""
    pred = load_ssp_model(path)
    if isinstance(pred, ReadoutPredictor) and pred.manifest.get("modes"):
        return ModesPredictor(pred.module, pred.meta)
    return pred
