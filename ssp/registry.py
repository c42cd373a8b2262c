"""Which predictor a model directory asks for: the one place that knows every model package.

``manifest.kind`` (validated by :class:`ssp.contracts.manifest.Manifest`) picks the class:
``ssp`` -> :class:`ssp.models.ssp.predictor.FieldPredictor`, or
:class:`ssp.models.ssp.predictor.ReadoutPredictor` with ``readout: agent`` (its subclass
:class:`ssp.models.ssp.modes_predictor.ModesPredictor` with a ``modes`` block); ``social-lstm`` ->
:class:`ssp.models.social_lstm.predictor.TrackPredictor`. All of them are
:class:`ssp.contracts.predictor.StagedPredictor`s (same ``load/predict/warmup`` interface).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ssp.contracts.manifest import Manifest
from ssp.contracts.predictor import StagedPredictor
from ssp.models.social_lstm.predictor import TrackPredictor
from ssp.models.ssp.modes_predictor import load_ssp_predictor

#: ``manifest.kind`` -> the loader of that model package (one entry per kind of
#: :data:`ssp.contracts.manifest.KINDS`).
LOADERS: dict[str, Callable[[str | Path], StagedPredictor]] = {
    "ssp": load_ssp_predictor,
    "social-lstm": TrackPredictor.load,
}


def load_predictor(path: str | Path) -> StagedPredictor:
    """Load a model directory (or its model.pt) with the predictor its manifest asks for.

    ``manifest["kind"]`` picks the loader of :data:`LOADERS` (module docstring).

    Raises:
        FileNotFoundError: no manifest.json or model.pt at ``path``.
        ssp.contracts.manifest.ManifestError: a malformed manifest or an unknown kind (a
            ValueError naming the file and the field).
    """
    p = Path(path)
    model_dir = p if p.is_dir() or not p.exists() else p.parent
    if not (model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"no model at {model_dir} (expected manifest.json and model.pt "
                                "there; a model store holds one such directory per model)")
    pt = model_dir / "model.pt" if p.is_dir() else p
    if not pt.is_file():
        raise FileNotFoundError(f"{model_dir} has a manifest.json but no {pt.name}")
    return LOADERS[Manifest.read(model_dir).kind](path)  # kind is validated: one of KINDS
