"""Export: `ssp export CHECKPOINT OUT_DIR` -> ``model.pt`` (TorchScript) + ``manifest.json``.

The TorchScript file loads with plain ``torch.jit.load`` (no project classes needed); its I/O
contract is in :mod:`ssp.models.ssp.predictor`. The manifest records everything needed to use and to
reproduce the model: variant, steps, raster and field descriptions, decoder thresholds, split,
training command, seed, data files, git commit, and the metrics measured at export time (ADE/FDE on
the split's test files for a leave-one-out model; on the val files for the ``all`` model, which
has no held-out scene).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.contracts.manifest import MANIFEST_VERSION, write_manifest
from ssp.core.calibration import fit_cv_covariance, fit_model_calibration, model_covariance, report
from ssp.core.constants import STEP_S
from ssp.core.geometry import DEFAULT_SPEC
from ssp.data.ethucy import data_dir
from ssp.data.windows import load_windows
from ssp.evaluation.benchmark import measure_metrics
from ssp.models.ssp.decoder import DecoderConfig
from ssp.models.ssp.fields import ASSOCIATION, LOCALIZATION, FieldMeta
from ssp.models.ssp.network import NetConfig, SSPNet
from ssp.models.ssp.predictor import load_ssp_model
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet
from ssp.models.ssp.train import evaluate_decoders, view_masks
from ssp.models.ssp.train_readout import modelled_errors
from ssp.training.loop import git_commit, subsample, training_record

log = logging.getLogger(__name__)



def field_block(model: SSPNet) -> dict[str, Any]:
    """The manifest's (and a run's ``meta``'s) ``fields`` block: the network's field metas,
    read back by :func:`ssp.models.ssp.predictor.field_metas`."""
    return {"localization": model.loc_meta.to_dict(), "association": model.assoc_meta.to_dict()}


def load_checkpoint(path: str | Path) -> tuple[SSPNet, dict[str, Any]]:
    """Rebuild the eager network from a training checkpoint; returns (model, checkpoint)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    cfg = NetConfig.from_dict(ckpt["meta"]["net"])
    fields = ckpt["meta"].get("fields", {})  # runs record their metas (older ones: defaults)
    model = SSPNet(cfg, loc_meta=FieldMeta.from_dict(fields.get("localization",
                                                                LOCALIZATION.to_dict())),
                   assoc_meta=FieldMeta.from_dict(fields.get("association",
                                                             ASSOCIATION.to_dict())))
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


def tune_decoder(model: SSPNet, split: str, n_windows: int = 150, seed: int = 0,
                 root: str | Path | None = None
                 ) -> tuple[DecoderConfig, list[dict[str, Any]]]:
    """Pick decoder thresholds on the split's *val* files (never its test files).

    Evaluates :data:`TUNING_GRID` on ``n_windows`` protocol windows of the val files (a fixed
    random subset, seed ``seed``) and keeps :func:`choose_decoder`'s row (the lowest ADE, ties
    within :data:`TIE_M` going to the cheaper gate-0 decoder). Returns the config and the table of
    results (recorded in the manifest).
    """
    windows = subsample(load_windows(split, "val", data_dir(root), protocol=True), n_windows,
                        seed)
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


def default_name(meta: dict[str, Any]) -> str:
    if meta["split"] in ("all", "world"):
        return "ssp-all"
    if meta.get("readout") == "agent":
        return f"ssp-{meta['split']}"
    return f"ssp-{meta['variant']}-{meta['split']}"


def export(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
           version: str | None = None, evaluate_metrics: bool = True,
           decoder: DecoderConfig | None = None, tune: bool = False,
           root: str | Path | None = None) -> dict[str, Any]:
    """Script the network, write ``model.pt`` and ``manifest.json``; returns the manifest.
    ``root``: the ETH/UCY directory the metrics and the tuning read (:func:`data_dir`).

    With ``tune``, the decoder thresholds are chosen on the split's val files first
    (:func:`tune_decoder`) and the table is recorded under ``decoder_tuning``.
    """
    model, ckpt = load_checkpoint(checkpoint)
    meta = ckpt["meta"]
    tuning = None
    if tune and decoder is None:
        decoder, tuning = tune_decoder(model, meta["split"], root=root)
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
        "step_s": STEP_S,
        "units": "metres",
        "raster": DEFAULT_SPEC.to_dict(),
        "fields": field_block(model),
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
                       "l_obs": [None, model.loc_meta.n_channels + 2, DEFAULT_SPEC.field_size,
                                 DEFAULT_SPEC.field_size]},
            "outputs": {"loc": [None, cfg.pred_steps, model.loc_meta.n_channels,
                                DEFAULT_SPEC.field_size, DEFAULT_SPEC.field_size],
                        "assoc": [None, cfg.pred_steps, model.assoc_meta.n_channels,
                                  DEFAULT_SPEC.field_size, DEFAULT_SPEC.field_size]},
        },
    }
    return _finish(out, manifest, meta["split"], root, evaluate_metrics)


def calibrate_readout(model: Any, split: str, root: str | Path | None = None
                      ) -> dict[str, Any]:
    """The manifest's ``calibration`` block, fitted on every protocol window of the split's
    *val* files: how the model's covariances are served
    (:func:`ssp.core.calibration.fit_model_calibration`) and the constant-velocity covariance
    of the fallbacks."""
    windows = load_windows(split, "val", data_dir(root), protocol=True)
    err, cov, obs_mod = modelled_errors(model, windows, view_masks(model.cfg.variant == "i4"))
    obs = np.concatenate([w.obs[w.eval_mask] for w in windows])
    gt = np.concatenate([w.fut[w.eval_mask] for w in windows])
    block = fit_model_calibration(err, cov, obs_mod)
    cv = fit_cv_covariance(obs, gt, model.cfg.pred_steps)
    cal = {"fitted_on": f"{split} val files, {len(windows)} protocol windows",
           "model": block, "cv": cv,
           "val_model": report(err, model_covariance(cov, obs_mod, block)),
           "val_model_uncalibrated": report(err, cov)}
    log.info("calibration on val: %s", json.dumps(cal["val_model"]))
    return cal


def export_readout(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
                   version: str | None = None, evaluate_metrics: bool = True,
                   root: str | Path | None = None) -> dict[str, Any]:
    """Export an agent read-out checkpoint (:mod:`ssp.models.ssp.readout`): ``model.pt`` and a
    manifest
    with the covariance calibration fitted on the split's val files."""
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
        "obs_steps": cfg.obs_steps, "pred_steps": cfg.pred_steps, "step_s": STEP_S,
        "units": "metres", "raster": DEFAULT_SPEC.to_dict(), "net": cfg.to_dict(),
        "readout_cfg": rcfg.to_dict(), "params": sum(p.numel() for p in model.parameters()),
        "split": meta["split"], "training": training_record(meta, ckpt),
        "calibration": calibrate_readout(model, meta["split"], root),
        "model_sha256": hashlib.sha256(pt.read_bytes()).hexdigest(),
        "io": {
            "inputs": {"occupancy": [None, cfg.obs_steps, s, s],
                       "semantics": [None, cfg.semantic_classes, s, s],
                       "tracks": [None, None, cfg.obs_steps, 2]},
            "outputs": {"positions": [None, None, cfg.pred_steps, 2],
                        "covariance": [None, None, cfg.pred_steps, 3]},
        },
    }
    return _finish(out, manifest, meta["split"], root, evaluate_metrics)


def _finish(out: Path, manifest: dict[str, Any], split: str, root: Any,
            evaluate_metrics: bool) -> dict[str, Any]:
    """Write the manifest and, with ``evaluate_metrics``, score the exported model
    (:func:`ssp.evaluation.benchmark.measure_metrics`) into it."""
    write_manifest(out, manifest)
    if evaluate_metrics:
        manifest["metrics"] = measure_metrics(load_ssp_model(out), split, root)
        write_manifest(out, manifest)
    log.info("exported %s to %s", manifest["name"], out)
    return manifest


# rescript_readout's parity bound: positions (px) and covariances (px^2, relative to the
# largest variance of the step) of the rebuilt file against the one it replaces.
RESCRIPT_ATOL = 1e-3


def rescript_readout(model_dir: str | Path, seed: int = 0) -> dict[str, Any]:
    """Rebuild an exported agent read-out ``model.pt`` from its own weights with the current
    code of :mod:`ssp.models.ssp.readout` (a faster form of the same function), after checking
    that the rebuilt module gives the old file's outputs on random occupancy maps and tracks
    with missing steps (:data:`RESCRIPT_ATOL`); the manifest's ``model_sha256`` is updated and
    ``rescripted`` records the file it replaced. Nothing is written when the check fails
    (``ValueError``). Returns the manifest."""
    out = Path(model_dir)
    manifest = json.loads((out / "manifest.json").read_text())
    if manifest.get("readout") != "agent":
        raise ValueError(f"{out}: not an agent read-out model (readout: "
                         f"{manifest.get('readout')!r})")
    pt = out / "model.pt"
    old = torch.jit.load(str(pt), map_location="cpu").eval()
    model = ReadoutNet(NetConfig.from_dict(manifest["net"]),
                       ReadoutConfig.from_dict(manifest["readout_cfg"]), DEFAULT_SPEC.size)
    state = model.state_dict()
    model.load_state_dict({k: v for k, v in old.state_dict().items() if k in state})
    new = torch.jit.script(model.eval())
    g = torch.Generator().manual_seed(seed)
    s, t_obs = DEFAULT_SPEC.size, model.cfg.obs_steps
    occ = (torch.rand(2, t_obs, s, s, generator=g) > 0.995).float()
    sem = (torch.rand(2, model.cfg.semantic_classes, s, s, generator=g) > 0.5).float()
    start = torch.rand(2, 64, 1, 2, generator=g) * (s - 40) + 20
    tracks = start + torch.randn(2, 64, 1, 2, generator=g) * 4 * torch.arange(
        t_obs, dtype=torch.float32).view(1, 1, -1, 1)
    tracks[:, ::5, :3] = float("nan")  # short histories
    tracks[:, ::7, :-1] = float("nan")  # the last step alone
    with torch.inference_mode():
        (p0, c0), (p1, c1) = old(occ, sem, tracks), new(occ, sem, tracks)
    scale = torch.maximum(c0[..., 0], c0[..., 2]).unsqueeze(-1)
    dp = float((p0 - p1).abs().max())
    dc = float(((c0 - c1).abs() / scale).max())
    if not (dp <= RESCRIPT_ATOL and dc <= RESCRIPT_ATOL):
        raise ValueError(f"{out}: the rebuilt model differs (positions {dp:.2e} px, "
                         f"covariance {dc:.2e} relative): not written")
    old_sha = manifest.get("model_sha256")
    new.save(str(pt))
    manifest["model_sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
    manifest["rescripted"] = {"from_sha256": old_sha, "git_commit": git_commit(),
                              "max_position_diff_px": dp, "max_covariance_diff_rel": dc}
    write_manifest(out, manifest)
    log.info("rescripted %s: positions within %.1e px, covariances %.1e", out, dp, dc)
    return manifest
