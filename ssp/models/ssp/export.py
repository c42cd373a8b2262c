"""Export: `ssp export CHECKPOINT OUT_DIR` -> ``model.pt`` (TorchScript) + ``manifest.json``.

The TorchScript file loads with plain ``torch.jit.load`` (no project classes needed); its I/O
contract is in :mod:`ssp.contracts.predictor`. The manifest records everything needed to use and to
reproduce the model: variant, steps, raster and field descriptions, decoder thresholds, split,
training command, seed, data files, git commit, and the metrics measured at export time (ADE/FDE on
the split's test files for a leave-one-out model; on the val files for the ``all`` model, which
has no held-out scene).
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import logging
import sys
from pathlib import Path
from typing import Any

import torch

from ssp.core.geometry import DEFAULT_SPEC
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION
from ssp.models.ssp.network import NetConfig, SSPNet

log = logging.getLogger(__name__)

MANIFEST_VERSION = 1


def load_checkpoint(path: str | Path) -> tuple[SSPNet, dict[str, Any]]:
    """Rebuild the eager network from a training checkpoint; returns (model, checkpoint)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    cfg = NetConfig.from_dict(ckpt["meta"]["net"])
    model = SSPNet(cfg)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


TUNING_GRID = [
    # gate_px: how far a chained estimate (from the association field) may snap to an H-map
    # peak; 0 chains on the association vectors alone.
    {"gate_px": g, "assoc_threshold": a, "peak_threshold": p}
    for g, a, p in ((4.0, 0.2, 0.15), (1.5, 0.2, 0.15), (0.0, 0.2, 0.15), (4.0, 0.05, 0.15),
                    (0.0, 0.05, 0.15), (4.0, 0.2, 0.5))
]
# Val ADE differences below this (metres) are taken as ties, and a tie goes to the cheaper
# decoder: gate 0 builds no H map (a 12-step decode of 1024 agents took 3.0 ms instead of 18.2,
# bench/bench_decoder.py). Between 150 val windows' ADEs, 2 mm is well inside the noise.
TIE_M = 0.002


def choose_decoder(rows: list[dict[str, Any]], tie_m: float = TIE_M) -> dict[str, Any]:
    """The tuning row to ship: among the rows within ``tie_m`` of the lowest ADE, the lowest
    ADE among those with ``gate_px == 0`` if any, else the lowest ADE."""
    best = min(r["ade"] for r in rows)
    near = [r for r in rows if r["ade"] <= best + tie_m]
    cheap = [r for r in near if r["gate_px"] <= 0]
    return min(cheap or near, key=lambda r: r["ade"])


def tune_decoder(model: SSPNet, split: str, n_windows: int = 150, seed: int = 0
                 ) -> tuple[DecoderConfig, list[dict[str, Any]]]:
    """Pick decoder thresholds on the split's *val* files (never its test files).

    Evaluates :data:`TUNING_GRID` on ``n_windows`` protocol windows of the val files (a fixed
    random subset, seed ``seed``) and keeps :func:`choose_decoder`'s row (the lowest ADE, ties
    within :data:`TIE_M` going to the cheaper gate-0 decoder). Returns the config and the table of
    results (recorded in the manifest).
    """
    from ssp.models.ssp.train import evaluate_decoders, load_windows, subsample, view_masks

    windows = subsample(load_windows(split, "val", None, protocol=True), n_windows, seed)
    masks = view_masks(model.cfg.variant == "i4")
    results = evaluate_decoders(model, windows, masks,
                                [DecoderConfig(**o) for o in TUNING_GRID])
    rows = []
    for overrides, res in zip(TUNING_GRID, results, strict=True):
        rows.append({**overrides, **res})
        log.info("decoder %s: val ADE %.4f FDE %.4f lost %.3f", overrides, res["ade"],
                 res["fde"], res["lost"])
    best = choose_decoder(rows)
    return DecoderConfig(**{k: best[k] for k in TUNING_GRID[0]}), rows


def training_record(meta: dict[str, Any], ckpt: dict[str, Any], **extra: Any
                    ) -> dict[str, Any]:
    """The manifest's ``training`` block (how to reproduce the model) from a checkpoint."""
    return {
        "command": meta["command"], "seed": meta["seed"], "lr": meta.get("lr"),
        "batch_size": meta.get("batch_size"), "epoch": ckpt.get("epoch"),
        "train_files": meta["train_files"], "val_files": meta["val_files"],
        "git_commit": meta["git_commit"], "val": ckpt.get("val"), **extra,
    }


def default_name(meta: dict[str, Any]) -> str:
    if meta["split"] == "all":
        return "ssp-all"
    if meta.get("readout") == "agent":
        return f"ssp-{meta['split']}"
    return f"ssp-{meta['variant']}-{meta['split']}"


def export(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
           version: str | None = None, evaluate_metrics: bool = True,
           decoder: DecoderConfig | None = None, tune: bool = False) -> dict[str, Any]:
    """Script the network, write ``model.pt`` and ``manifest.json``; returns the manifest.

    With ``tune``, the decoder thresholds are chosen on the split's val files first
    (:func:`tune_decoder`) and the table is recorded under ``decoder_tuning``.
    """
    model, ckpt = load_checkpoint(checkpoint)
    meta = ckpt["meta"]
    tuning = None
    if tune and decoder is None:
        decoder, tuning = tune_decoder(model, meta["split"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scripted = torch.jit.script(model)
    pt = out / "model.pt"
    scripted.save(str(pt))
    cfg = model.cfg
    manifest: dict[str, Any] = {
        "manifest_version": MANIFEST_VERSION,
        "name": name or default_name(meta),
        "version": version or dt.date.today().strftime("%Y.%m.%d"),
        "variant": cfg.variant,
        "uses_semantics": cfg.variant == "i4",
        "obs_steps": cfg.obs_steps,
        "pred_steps": cfg.pred_steps,
        "step_s": 0.4,
        "units": "metres",
        "raster": DEFAULT_SPEC.to_dict(),
        "fields": {"localization": LOCALIZATION.to_dict(), "association": ASSOCIATION.to_dict()},
        "decoder": (decoder or DecoderConfig()).to_dict(),
        "decoder_tuning": tuning,
        "net": cfg.to_dict(),
        "params": sum(p.numel() for p in model.parameters()),
        "split": meta["split"],
        "training": training_record(meta, ckpt),
        "model_sha256": hashlib.sha256(pt.read_bytes()).hexdigest(),
        "io": {
            "inputs": {"occupancy": [None, cfg.obs_steps, DEFAULT_SPEC.size, DEFAULT_SPEC.size],
                       "semantics": [None, cfg.semantic_classes, DEFAULT_SPEC.size,
                                     DEFAULT_SPEC.size],
                       "l_obs": [None, 5, DEFAULT_SPEC.field_size, DEFAULT_SPEC.field_size]},
            "outputs": {"loc": [None, cfg.pred_steps, 3, DEFAULT_SPEC.field_size,
                                DEFAULT_SPEC.field_size],
                        "assoc": [None, cfg.pred_steps, 5, DEFAULT_SPEC.field_size,
                                  DEFAULT_SPEC.field_size]},
        },
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if evaluate_metrics:
        manifest["metrics"] = measure_metrics(out, meta["split"])
        (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    log.info("exported %s to %s", manifest["name"], out)
    return manifest


def calibrate_readout(model: Any, split: str) -> dict[str, Any]:
    """The manifest's ``calibration`` block, fitted on every protocol window of the split's
    *val* files: the per-step re-mapping of the model's covariances
    (:func:`ssp.core.calibration.fit_power`) and the constant-velocity covariance of the fallbacks."""
    import numpy as np

    from ssp.core.calibration import apply_power, fit_cv_covariance, fit_power, report
    from ssp.models.ssp.train import load_windows, view_masks
    from ssp.models.ssp.train_readout import predict_windows

    windows = load_windows(split, "val", None, protocol=True)
    res = predict_windows(model, windows, view_masks(model.cfg.variant == "i4"))
    mod = np.concatenate([r[3] for r in res])
    err = np.concatenate([r[0] - r[2] for r in res])[mod]
    cov = np.concatenate([r[1] for r in res])[mod]
    power = fit_power(err, cov)
    obs = np.concatenate([w.obs[w.eval_mask] for w in windows])
    gt = np.concatenate([w.fut[w.eval_mask] for w in windows])
    cv = fit_cv_covariance(obs, gt, model.cfg.pred_steps)
    cal = {"fitted_on": f"{split} val files, {len(windows)} protocol windows",
           "model_power": power, "cv": cv,
           "val_model": report(err, apply_power(cov, power)),
           "val_model_uncalibrated": report(err, cov)}
    log.info("calibration on val: %s", json.dumps(cal["val_model"]))
    return cal


def export_readout(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
                   version: str | None = None, evaluate_metrics: bool = True
                   ) -> dict[str, Any]:
    """Export an agent read-out checkpoint (:mod:`ssp.models.ssp.readout`): ``model.pt`` and a manifest
    with the covariance calibration fitted on the split's val files."""
    from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    meta = ckpt["meta"]
    cfg = NetConfig.from_dict(meta["net"])
    rcfg = ReadoutConfig.from_dict(meta["readout_cfg"])
    model = ReadoutNet(cfg, rcfg, DEFAULT_SPEC.size)
    model.load_state_dict(ckpt["model"])
    model.eval()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pt = out / "model.pt"
    torch.jit.script(model).save(str(pt))
    s = DEFAULT_SPEC.size
    manifest: dict[str, Any] = {
        "manifest_version": MANIFEST_VERSION, "kind": "ssp", "readout": "agent",
        "name": name or default_name(meta),
        "version": version or dt.date.today().strftime("%Y.%m.%d"),
        "variant": cfg.variant, "uses_semantics": cfg.variant == "i4",
        "obs_steps": cfg.obs_steps, "pred_steps": cfg.pred_steps, "step_s": 0.4,
        "units": "metres", "raster": DEFAULT_SPEC.to_dict(), "net": cfg.to_dict(),
        "readout_cfg": rcfg.to_dict(), "params": sum(p.numel() for p in model.parameters()),
        "split": meta["split"], "training": training_record(meta, ckpt),
        "calibration": calibrate_readout(model, meta["split"]),
        "model_sha256": hashlib.sha256(pt.read_bytes()).hexdigest(),
        "io": {
            "inputs": {"occupancy": [None, cfg.obs_steps, s, s],
                       "semantics": [None, cfg.semantic_classes, s, s],
                       "tracks": [None, None, cfg.obs_steps, 2]},
            "outputs": {"positions": [None, None, cfg.pred_steps, 2],
                        "covariance": [None, None, cfg.pred_steps, 3]},
        },
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if evaluate_metrics:
        manifest["metrics"] = measure_metrics(out, meta["split"])
        (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    log.info("exported %s to %s", manifest["name"], out)
    return manifest


def measure_metrics(model_dir: Path, split: str) -> dict[str, Any]:
    """ADE/FDE of an exported model: split's test files, or val files for ``all``."""
    from ssp.evaluation.benchmark import ModelMethod, evaluate, evaluate_windows

    method = ModelMethod(model_dir)
    if split == "all":
        from ssp.models.ssp.train import load_windows

        windows = load_windows("all", "val", None, protocol=True)
        res = evaluate_windows(method, windows, label="all/val")
        return {"val_files": res}
    return {"test": evaluate(method, [split])[split]}


def add_parser(sub: Any) -> None:
    p = sub.add_parser("export", help="export a checkpoint to TorchScript + manifest.json",
                       description="Write OUT_DIR/model.pt and OUT_DIR/manifest.json. The "
                       "service serves a model under its directory's name, so that is the "
                       "manifest's name too (unless --name).")
    p.add_argument("checkpoint", help="training checkpoint, e.g. runs/<run>/best.pt")
    p.add_argument("out_dir", nargs="?", default=None,
                   help="model directory (default: <store>/<name>, e.g. model_store/my-model)")
    p.add_argument("--name", default=None, help="model name (default: OUT_DIR's name)")
    p.add_argument("--store", default="model_store",
                   help="model store used when OUT_DIR is not given (default model_store)")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing model directory (refused without it)")
    p.add_argument("--version", default=None)
    p.add_argument("--no-metrics", action="store_true", help="skip the test-set evaluation")
    p.add_argument("--tune-decoder", action="store_true",
                   help="choose decoder thresholds on the split's val files first")
    p.set_defaults(func=_run)


def export_target(out_dir: str | None, name: str | None, store: str, force: bool
                  ) -> tuple[Path, str]:
    """The model directory and manifest name of an export: ``out_dir`` (default
    ``<store>/<name>``) and ``name`` (default the directory's name, the name the service serves
    it under). Refuses (:class:`ssp.cli.UserError`) to write over an existing model unless
    ``force``."""
    from ssp.core.errors import UserError

    if out_dir is None and name is None:
        raise UserError("give OUT_DIR (e.g. model_store/my-model) or --name NAME")
    out = Path(out_dir) if out_dir is not None else Path(store) / str(name)
    name = name or out.resolve().name
    if name != out.resolve().name:
        log.warning("the manifest says %r but the service serves %s as %r", name, out,
                    out.resolve().name)
    existing = [f for f in ("model.pt", "manifest.json") if (out / f).exists()]
    if existing and not force:
        raise UserError(f"{out} already holds a model ({', '.join(existing)}); pass --force to "
                        "overwrite it, or choose another directory")
    return out, name


def flag_untrained(out: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Record ``untrained`` in ``out/manifest.json`` (the checkpoint is epoch 0: no training
    step beat the untrained network on validation, often a too short ``--max-minutes``) and
    warn about it; returns the manifest."""
    untrained = (manifest.get("training") or {}).get("epoch") == 0
    manifest["untrained"] = untrained
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if untrained:
        msg = (f"WARNING: {manifest['name']} is the UNTRAINED network (epoch 0 was kept: no "
               "epoch beat it on validation); train longer (--max-minutes, --epoch-windows) "
               "or export another checkpoint. The manifest says \"untrained\": true.")
        log.warning(msg)
        print(msg, file=sys.stderr)
    return manifest


def _run(args: argparse.Namespace) -> int:
    from ssp.models.social_lstm import model as social_lstm

    out, name = export_target(args.out_dir, args.name, args.store, args.force)
    meta = torch.load(args.checkpoint, map_location="cpu", weights_only=False).get("meta", {})
    if social_lstm.is_slstm_checkpoint(args.checkpoint):
        m = social_lstm.export(args.checkpoint, out, name, args.version,
                               evaluate_metrics=not args.no_metrics)
    elif meta.get("readout") == "agent":
        m = export_readout(args.checkpoint, out, name, args.version,
                           evaluate_metrics=not args.no_metrics)
    else:
        m = export(args.checkpoint, out, name, args.version,
                   evaluate_metrics=not args.no_metrics, tune=args.tune_decoder)
    m = flag_untrained(out, m)
    print(json.dumps({"name": m["name"], "path": str(out), "untrained": m["untrained"],
                      "metrics": m.get("metrics")}, indent=1))
    return 0
