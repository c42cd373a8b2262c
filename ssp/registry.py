"""Which predictor a model directory asks for: the one place that knows every model package.

``manifest.kind`` (validated by :class:`ssp.contracts.manifest.Manifest`) picks the class:
``ssp`` -> :class:`ssp.models.ssp.predictor.FieldPredictor`, or
:class:`ssp.models.ssp.predictor.ReadoutPredictor` with ``readout: agent``; ``social-lstm`` ->
:class:`ssp.models.social_lstm.predictor.TrackPredictor`. All of them are
:class:`ssp.contracts.predictor.StagedPredictor`s (same ``load/predict/warmup`` interface).
"""

from __future__ import annotations

import json
from pathlib import Path

from ssp.contracts.predictor import StagedPredictor
from ssp.models.social_lstm.predictor import TrackPredictor
from ssp.models.ssp.predictor import load_ssp_model


def load_predictor(path: str | Path) -> StagedPredictor:
    """Load a model directory (or its model.pt) with the predictor its manifest asks for.

    ``manifest["kind"]``: absent or ``"ssp"`` -> :func:`ssp.models.ssp.predictor.load_ssp_model`
    (a ``FieldPredictor``, or a ``ReadoutPredictor`` when ``manifest["readout"]`` is ``"agent"``); ``"social-lstm"`` ->
    :class:`ssp.models.social_lstm.predictor.TrackPredictor` (same ``load/predict/warmup`` interface and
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
    if kind == "ssp":
        return load_ssp_model(path, manifest)
    if kind == "social-lstm":
        return TrackPredictor.load(path)
    raise ValueError(f"{model_dir}: unknown model kind {kind!r} (expected 'ssp' or "
                     "'social-lstm')")
