"""Export of a mode-head run (``ssp export runs/modes-<split>/best.pt model_store/ssp-<split>``).

The run's checkpoint carries its frozen base (the read-out's weights and manifest), so the
export needs no other file: :class:`ssp.models.ssp.modes.ModesNet` is built from both, scripted,
and checked to give the base's ``forward`` outputs exactly (``modes.parity``: the answer without
modes is the base's, to the bit). The manifest is the base's (its calibration and metrics stay
valid: the same function) with a ``modes`` block:

* ``components``, ``rank``: the head; ``training``: the run's command, epoch, val scores;
* ``calibration``: a temperature per ``K`` and per-step variance factors fitted on the split's
  val files
  (:func:`ssp.evaluation.multimodal.fit_mode_calibration`) from the raw modes of every val
  protocol window; ``val_raw`` / ``val``: the val scores before and after;
* ``cv_modes``: the fallbacks' constant-velocity scale mixture, fitted on the same val agents
  (:func:`ssp.core.mixture.fit_cv_mixture`);
* ``metrics``: the calibrated modes scored on the test files (val files for ``all``), as
  ``ssp eval --method model --modes`` re-measures them.
"""

from __future__ import annotations

import copy
import datetime as dt
import hashlib
import logging
from pathlib import Path
from typing import Any

import torch

from ssp.contracts.manifest import write_manifest
from ssp.contracts.predictor import load_torchscript
from ssp.core.geometry import DEFAULT_SPEC
from ssp.core.mixture import fit_cv_mixture
from ssp.data.ethucy import data_dir
from ssp.data.windows import load_windows
from ssp.evaluation.modes_run import collect_modes, measure_modes
from ssp.evaluation.multimodal import fit_mode_calibration, mode_metrics, retemper, temper
from ssp.models.ssp.modes import ModesConfig, ModesNet
from ssp.models.ssp.modes_predictor import ModesPredictor
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet
from ssp.training.loop import git_commit

log = logging.getLogger(__name__)


def build(ckpt: dict[str, Any]) -> tuple[ModesNet, ReadoutNet]:
    """The eager :class:`ModesNet` of a mode-head checkpoint and its frozen base."""
    meta = ckpt["meta"]
    base = meta["base"]["manifest"]
    cfg, rcfg = NetConfig.from_dict(base["net"]), ReadoutConfig.from_dict(base["readout_cfg"])
    net = ModesNet(cfg, rcfg, ModesConfig.from_dict(meta["modes_cfg"]), DEFAULT_SPEC.size)
    state = {**meta["base"]["state"], **{f"mode_head.{k}": v for k, v in ckpt["model"].items()}}
    net.load_state_dict(state)
    ref = ReadoutNet(cfg, rcfg, DEFAULT_SPEC.size)
    ref.load_state_dict(meta["base"]["state"])
    return net.eval(), ref.eval()


def parity(new: torch.jit.ScriptModule, ref: ReadoutNet, seed: int = 0) -> dict[str, float]:
    """The largest differences of ``new.forward`` to the base's on random maps and tracks
    (short histories, lone last steps): 0.0 when the answer without modes is unchanged."""
    g = torch.Generator().manual_seed(seed)
    s, t_obs = DEFAULT_SPEC.size, ref.cfg.obs_steps
    occ = (torch.rand(2, t_obs, s, s, generator=g) > 0.995).float()
    sem = (torch.rand(2, ref.cfg.semantic_classes, s, s, generator=g) > 0.5).float()
    start = torch.rand(2, 64, 1, 2, generator=g) * (s - 40) + 20
    tracks = start + torch.randn(2, 64, 1, 2, generator=g) * 4 * torch.arange(
        t_obs, dtype=torch.float32).view(1, 1, -1, 1)
    tracks[:, ::5, :3] = float("nan")
    tracks[:, ::7, :-1] = float("nan")
    old = torch.jit.script(ref)
    with torch.inference_mode():
        (p0, c0), (p1, c1) = old(occ, sem, tracks), new(occ, sem, tracks)
    return {"max_position_diff_px": float((p0 - p1).abs().max()),
            "max_covariance_diff_px2": float((c0 - c1).abs().max())}


def export_modes(checkpoint: str | Path, out_dir: str | Path, name: str | None = None,
                 version: str | None = None, evaluate_metrics: bool = True,
                 root: str | Path | None = None) -> dict[str, Any]:
    """Script, calibrate on val and score a mode-head checkpoint (module docstring); returns
    the manifest written to ``out_dir``."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    meta = ckpt["meta"]
    net, ref = build(ckpt)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pt = out / "model.pt"
    scripted = torch.jit.script(net)
    same = parity(scripted, ref)
    if same["max_position_diff_px"] or same["max_covariance_diff_px2"]:
        raise ValueError(f"the modes model's forward differs from its base's: {same}")
    scripted.save(str(pt))
    manifest = copy.deepcopy(meta["base"]["manifest"])
    for key in ("rescripted", "untrained"):
        manifest.pop(key, None)
    split = meta["split"]
    manifest.update({
        "name": name or manifest["name"], "params": sum(p.numel() for p in net.parameters()),
        "version": version or dt.date.today().strftime("%Y.%m.%d"),
        "model_sha256": hashlib.sha256(pt.read_bytes()).hexdigest()})
    manifest["io"]["outputs_modes"] = {
        "method": "forward_modes(occupancy, semantics, tracks, k, temperature, scales)",
        "probability": [None, None, "k"], "mode_positions": [None, None, "k", 12, 2],
        "mode_covariance": [None, None, "k", 12, 3]}
    manifest["modes"] = {
        **ModesConfig.from_dict(meta["modes_cfg"]).to_dict(),
        "training": {"command": meta["command"], "epoch": ckpt.get("epoch"),
                     "val": ckpt.get("val"), "git_commit": meta["git_commit"],
                     "base_sha256": meta["base"]["manifest"].get("model_sha256"),
                     "train_rows": meta.get("train_rows"), "export_commit": git_commit()},
        "parity": same}
    write_manifest(out, manifest)
    calibrate(out, manifest, split, root)
    if evaluate_metrics:
        pred = ModesPredictor(*load_torchscript(out))
        manifest["modes"]["metrics"] = measure_modes(pred, split, root)
        write_manifest(out, manifest)
    log.info("exported %s (modes) to %s", manifest["name"], out)
    return manifest


def calibrate(out: Path, manifest: dict[str, Any], split: str, root: str | Path | None
              ) -> None:
    """Fit the modes' calibration and the fallbacks' CV mixture on the split's val files and
    write them into the manifest (module docstring)."""
    module, meta = load_torchscript(out)
    raw = ModesPredictor(module, meta, raw=True)
    windows = load_windows(split, "val", data_dir(root), protocol=True)
    d = collect_modes(raw, windows, raw.max_modes, root)
    cal = fit_mode_calibration(d["prob"], d["pos"], d["cov"], d["gt"])
    cal["fitted_on"] = f"{split} val files, {len(windows)} protocol windows"
    block = manifest["modes"]
    block["val_raw"] = slim(mode_metrics(d["prob"], d["pos"], d["cov"], d["gt"],
                                         d["interact"]))
    scales = torch.tensor(cal["scales"], dtype=torch.float64).view(1, 1, -1, 1).numpy()
    t = cal["temperatures"]
    block["val"] = slim(mode_metrics(temper(d["prob"], t[-1]), d["pos"], d["cov"] * scales,
                                     d["gt"], d["interact"],
                                     retemper(d["prob"], 1.0, t[min(6, len(t)) - 1], 6)))
    block["calibration"] = cal
    block["cv_modes"] = fit_cv_mixture(d["obs"], d["gt"], manifest["calibration"]["cv"],
                                       manifest["pred_steps"])
    write_manifest(out, manifest)
    log.info("modes calibration on val: %s", cal)


def slim(metrics: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` without the reliability rows (kept for the test scores only)."""
    return {k: v for k, v in metrics.items() if not k.startswith("reliability")}
