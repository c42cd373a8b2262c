"""Which predictor serves an SSP model directory: the manifest decides (above the predictors
of :mod:`ssp.models.ssp.predictor` and :mod:`ssp.models.ssp.modes_predictor`, so neither
imports the other's subclass)."""

from __future__ import annotations

from pathlib import Path

from ssp.contracts.predictor import load_torchscript
from ssp.models.ssp.modes_predictor import ModesPredictor
from ssp.models.ssp.predictor import FieldPredictor, ReadoutPredictor


def load_ssp_model(path: str | Path) -> FieldPredictor | ReadoutPredictor:
    """An SSP model directory (or its model.pt) as the predictor its manifest asks for:
    :class:`ReadoutPredictor` with ``readout: agent`` (its subclass
    :class:`ssp.models.ssp.modes_predictor.ModesPredictor` when the manifest has a ``modes``
    block), else :class:`FieldPredictor`."""
    module, meta = load_torchscript(path)
    if meta.readout == "agent" and meta.raw.get("modes"):
        return ModesPredictor(module, meta)
    if meta.readout == "agent":
        return ReadoutPredictor(module, meta)
    return FieldPredictor(module, meta)
