"""Social-LSTM export: ``model.pt`` (TorchScript) + ``manifest.json`` (``slstm-<split>``).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
from pathlib import Path
from typing import Any

import torch

from ssp.contracts.manifest import MANIFEST_VERSION, write_manifest
from ssp.core.constants import STEP_S
from ssp.core.geometry import DEFAULT_SPEC
from ssp.evaluation.benchmark import measure_metrics
from ssp.models.social_lstm.model import (
    KIND,
    VARIANT,
    SLSTMConfig,
    SocialLSTM,
)
from ssp.models.social_lstm.predictor import TrackPredictor
from ssp.training.loop import training_record

log = logging.getLogger(__name__)

def is_slstm_checkpoint(path: str | Path) -> bool:
    """True when a training checkpoint was written by :func:`train`."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return ckpt.get("meta", {}).get("variant") == VARIANT


def load_checkpoint(path: str | Path) -> tuple[SocialLSTM, dict[str, Any]]:
    """Rebuild the eager network from a checkpoint; returns (model, checkpoint)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = SocialLSTM(SLSTMConfig.from_dict(ckpt["meta"]["net"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


def default_name(split: str) -> str:
    return f"{VARIANT}-{split}"


def build_manifest(model: SocialLSTM, meta: dict[str, Any], ckpt: dict[str, Any],
                   name: str, version: str, model_sha256: str) -> dict[str, Any]:
    """The manifest of an exported Social-LSTM (same layout as
    :func:`ssp.models.ssp.export.export`'s)."""
    cfg = model.cfg
    return {
        "manifest_version": MANIFEST_VERSION,
        "kind": KIND,
        "name": name,
        "version": version,
        "variant": VARIANT,
        "uses_semantics": False,
        "obs_steps": cfg.obs_steps,
        "pred_steps": cfg.pred_steps,
        "step_s": STEP_S,
        "units": "metres",
        "raster": DEFAULT_SPEC.to_dict(),
        "social": {"grid": cfg.grid, "cell_m": cfg.cell_m,
                   "neighbourhood_m": cfg.grid * cfg.cell_m, "pooling": "sum of h_{t-1}",
                   "scene": "agents of one raster window"},
        "confidence": "not modelled: 1.0 for every step",
        "net": cfg.to_dict(),
        "params": sum(p.numel() for p in model.parameters()),
        "split": meta["split"],
        "training": training_record(
            meta, ckpt, loss="mean squared L2 position error over the 12 predicted steps"),
        "model_sha256": model_sha256,
        "io": {"inputs": {"tracks": [None, cfg.obs_steps, 2], "counts": [None]},
               "outputs": {"positions": [None, cfg.pred_steps, 2]}},
    }


def export(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
           version: str | None = None, evaluate_metrics: bool = True,
           root: str | Path | None = None) -> dict[str, Any]:
    """Script the network, write ``model.pt`` and ``manifest.json``; returns the manifest.

    Metrics (``evaluate_metrics``) are measured as for SSP by
    :func:`ssp.evaluation.benchmark.measure_metrics`
    (``ssp eval --method model`` on the split's test files, val files for ``all``), which needs
    :func:`ssp.registry.load_predictor`.
    """
    model, ckpt = load_checkpoint(checkpoint)
    meta = ckpt["meta"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scripted = torch.jit.script(model)
    pt = out / "model.pt"
    scripted.save(str(pt))
    manifest = build_manifest(model, meta, ckpt, name or default_name(meta["split"]),
                              version or dt.date.today().strftime("%Y.%m.%d"),
                              hashlib.sha256(pt.read_bytes()).hexdigest())
    write_manifest(out, manifest)
    if evaluate_metrics:
        manifest["metrics"] = measure_metrics(TrackPredictor.load(out), meta["split"], root)
        write_manifest(out, manifest)
    log.info("exported %s to %s", manifest["name"], out)
    return manifest
