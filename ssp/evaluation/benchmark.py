"""ETH/UCY leave-one-out evaluation: ADE/FDE of a method on the protocol windows of each split.

A *method* is a callable ``method(windows: list[SceneWindow]) -> list[np.ndarray]`` returning,
per window, ``[M, 12, 2]`` predicted positions in metres for all M agents of the window; only the
``eval_mask`` rows are scored. A method may also have ``run(windows) -> MethodOutput``, which
adds per-agent boolean flags (``[M]`` per window); the evaluation reports the share of eval agents
carrying each flag. Built-in methods (:func:`make_method`):

* ``cv``, ``linear``: the baselines of :mod:`ssp.core.baselines`.
* ``oracle``: ground-truth futures encoded into fields
(:func:`ssp.models.ssp.fields.encode_targets`) and
  decoded by the real decoder: the ceiling of the representation. Reports ``chained`` (all 12
  steps within :data:`CHAIN_TOL_M` of the agent's own ground truth and not lost), ``lost``
  (decoder status lost), ``swapped`` (the rest: drifted onto or swapped with a neighbour),
  ``crowded`` (share of eval agents with a neighbour within :data:`CROWD_M` at some step 7..19)
  and ``swapped_crowded`` (share of the swapped agents that are crowded).
* ``model``: a trained model directory through :class:`ssp.models.ssp.predictor.FieldPredictor`, as
the
  service runs it: agents the decoder loses fall back to constant velocity (``fallback``).

Metrics: ADE = mean L2 error over the 12 future steps, FDE = L2 error at the 12th step, both in
metres, averaged over all eval agents of all windows of a split's test files; ``*_norm`` divide by
the raster window side (``RasterSpec().extent_m`` = 25.6 m, i.e. pixels / 256). ``average`` is the
unweighted mean over splits (as in the README table); its ``windows``/``agents`` are totals.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ssp.contracts.predictor import StagedPredictor, WindowInput
from ssp.core.baselines import constant_velocity, linear_fit
from ssp.core.calibration import report as calibration_report
from ssp.core.constants import OBS_STEPS, PRED_STEPS
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.data.ethucy import SPLITS, data_dir
from ssp.data.semantics import load_view_mask
from ssp.data.windows import SceneWindow, load_windows, placement, pooled, windows_for_split

log = logging.getLogger(__name__)

CHAIN_TOL_M = 0.3
CROWD_M = 0.3  # "crowded": a neighbour this close (metres) at some step 7..19
INTERACT_M = 1.5  # the interaction subset: a neighbour this close at the last observed step
CHUNK_WINDOWS = 128  # windows per method call (progress logging granularity)
PROGRESS_EVERY_S = 5.0

Method = Callable[[list[SceneWindow]], list[np.ndarray]]


@dataclass
class MethodOutput:
    """Predictions plus per-agent flags.

    Attributes:
        predictions: per window ``[M, 12, 2]`` metres.
        flags: flag name -> per window ``[M]`` bool.
        covariance: per window ``[M, 12, 3]`` m^2 ``(xx, xy, yy)`` of every prediction, or
            None for a method without uncertainty.
    """

    predictions: list[np.ndarray]
    flags: dict[str, list[np.ndarray]] = field(default_factory=dict)
    covariance: list[np.ndarray] | None = None


def _run(method: Method, windows: list[SceneWindow]) -> MethodOutput:
    run = getattr(method, "run", None)
    if run is not None:
        return run(windows)
    return MethodOutput(list(method(windows)))


# --- baselines ------------------------------------------------------------------------------

def _per_agent(fn: Callable[[np.ndarray], np.ndarray], windows: list[SceneWindow]
               ) -> list[np.ndarray]:
    """Apply an ``[N, 8, 2] -> [N, 12, 2]`` function to all agents of all windows at once."""
    if not windows:
        return []
    obs = np.concatenate([w.obs for w in windows])
    pred = fn(obs)
    splits = np.cumsum([w.n_agents for w in windows])[:-1]
    return np.split(pred, splits)


def cv_method(windows: list[SceneWindow]) -> list[np.ndarray]:
    """Constant velocity for every agent (metres)."""
    return _per_agent(constant_velocity, windows)


def linear_method(windows: list[SceneWindow]) -> list[np.ndarray]:
    """Linear fit through the 8 observations for every agent (metres)."""
    return _per_agent(linear_fit, windows)


# --- oracle ---------------------------------------------------------------------------------


def crowded(tracks: np.ndarray, radius_m: float) -> np.ndarray:
    """``[M, T, 2]`` -> ``[M]`` bool: another agent within ``radius_m`` at some common step."""
    d = np.linalg.norm(tracks[:, None] - tracks[None], axis=-1)  # [M, M, T], NaN if absent
    d = np.where(np.isnan(d), np.inf, d)
    ar = np.arange(len(tracks))
    d[ar, ar] = np.inf
    return (d < radius_m).any(axis=(1, 2))


# --- trained model --------------------------------------------------------------------------

class ModelMethod:
    """A trained model, run as the service runs it (see module docstring).

    Agents with a finite step-7 observation are predicted by ``predictor`` (any
    :class:`ssp.contracts.predictor.StagedPredictor`, e.g. from
    :func:`ssp.registry.load_predictor`); the others, and those the decoder reports lost, get
    constant velocity (flag ``fallback``). ``decoder_overrides`` replace fields of the
    predictor's ``decoder`` (SSP field models).
    """

    def __init__(self, predictor: StagedPredictor, root: str | Path | None = None,
                 batch_size: int = 16, decoder_overrides: dict[str, Any] | None = None) -> None:
        self.root = data_dir(root)
        self.batch_size = int(batch_size)
        self.predictor = predictor
        if decoder_overrides:
            self.predictor.decoder = replace(self.predictor.decoder, **decoder_overrides)
        if (self.predictor.obs_steps, self.predictor.pred_steps) != (OBS_STEPS, PRED_STEPS):
            raise ValueError(f"model predicts {self.predictor.obs_steps} -> "
                             f"{self.predictor.pred_steps} steps; the benchmark is 8 -> 12")
        self.uses_semantics = bool(self.predictor.manifest.get("uses_semantics", False))
        self._sem_cache: dict[str, np.ndarray | None] = {}
        self.timing_ms: dict[str, float] = {"rasterise": 0.0, "forward": 0.0, "decode": 0.0}

    def _semantics(self, view: str) -> np.ndarray | None:
        if not self.uses_semantics:
            return None
        if view not in self._sem_cache:
            self._sem_cache[view] = load_view_mask(view)
        return self._sem_cache[view]

    def run(self, windows: list[SceneWindow]) -> MethodOutput:
        preds = cv_method(windows)
        fallback = [~np.isfinite(w.tracks[:, OBS_STEPS - 1]).all(-1) for w in windows]
        covs: list[np.ndarray] | None = None
        if self.predictor.calibration:
            covs = [self.predictor.fallback_covariance(w.obs) for w in windows]
        for b0 in range(0, len(windows), self.batch_size):
            batch = list(range(b0, min(b0 + self.batch_size, len(windows))))
            items, used = [], []
            for i in batch:
                w = windows[i]
                has = ~fallback[i]
                if not has.any():
                    continue
                win = placement(w, self.root, self.predictor.spec)
                items.append(WindowInput(win, w.obs[has], semantics=self._semantics(w.view)))
                used.append((i, has))
            if not items:
                continue
            out = self.predictor.predict(items)
            for k, v in out.timing_ms.items():
                self.timing_ms[k] = self.timing_ms.get(k, 0.0) + v
            for (i, has), wo in zip(used, out.windows, strict=True):
                rows = np.nonzero(has)[0]
                ok = ~wo.lost
                preds[i][rows[ok]] = wo.positions_m[ok]
                fallback[i][rows[~ok]] = True
                if covs is not None and wo.covariance_m2 is not None:
                    covs[i][rows[ok]] = wo.covariance_m2[ok]
        return MethodOutput(preds, {"fallback": fallback}, covs)

    def __call__(self, windows: list[SceneWindow]) -> list[np.ndarray]:
        return self.run(windows).predictions


# --- metrics --------------------------------------------------------------------------------

def interacting(last: np.ndarray, radius_m: float = INTERACT_M) -> np.ndarray:
    """``last [M, 2]`` positions at the last observed step (NaN = absent) -> ``[M]`` bool: another
    agent of the window is within ``radius_m`` (the interaction subset)."""
    d = np.linalg.norm(last[:, None] - last[None, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return (np.nan_to_num(d, nan=np.inf) <= radius_m).any(1)


def displacement_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``[N, T, 2]`` predictions and ground truth -> ``[N, T]`` L2 errors (same unit)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def evaluate_windows(method: Method, windows: list[SceneWindow],
                     spec: RasterSpec = DEFAULT_SPEC, label: str = "") -> dict[str, Any]:
    """Score a method on windows: ``{"ade", "fde", "ade_norm", "fde_norm", "windows",
    "agents", <flag fractions>}`` (see module docstring)."""
    errs: list[np.ndarray] = []
    flags: dict[str, list[np.ndarray]] = {"interact": []}
    cal_err: list[np.ndarray] = []
    cal_cov: list[np.ndarray] = []
    t0 = last_log = time.perf_counter()
    for c0 in range(0, len(windows), CHUNK_WINDOWS):
        chunk = windows[c0:c0 + CHUNK_WINDOWS]
        out = _run(method, chunk)
        if len(out.predictions) != len(chunk):
            raise ValueError(f"method returned {len(out.predictions)} predictions for "
                             f"{len(chunk)} windows")
        for j, (w, p) in enumerate(zip(chunk, out.predictions, strict=True)):
            if p.shape != (w.n_agents, PRED_STEPS, 2):
                raise ValueError(f"prediction shape {p.shape}, expected "
                                 f"{(w.n_agents, PRED_STEPS, 2)}")
            errs.append(displacement_errors(p[w.eval_mask], w.fut[w.eval_mask]))
            flags["interact"].append(interacting(w.tracks[:, OBS_STEPS - 1])[w.eval_mask])
            if out.covariance is not None:
                cal_err.append(p[w.eval_mask] - w.fut[w.eval_mask])
                cal_cov.append(out.covariance[j][w.eval_mask])
            for name, per_window in out.flags.items():
                flags.setdefault(name, []).append(np.asarray(per_window[j])[w.eval_mask])
        now = time.perf_counter()
        if now - last_log >= PROGRESS_EVERY_S:
            last_log = now
            log.info("%s: %d/%d windows, %.1f s", label or "eval",
                     min(c0 + CHUNK_WINDOWS, len(windows)), len(windows), now - t0)
    e = np.concatenate(errs) if errs else np.zeros((0, PRED_STEPS))
    n = len(e)
    ade = float(e.mean()) if n else float("nan")
    fde = float(e[:, -1].mean()) if n else float("nan")
    res: dict[str, Any] = {"ade": ade, "fde": fde, "ade_norm": ade / spec.extent_m,
                           "fde_norm": fde / spec.extent_m, "windows": len(windows), "agents": n}
    flag_arrays = {k: np.concatenate(v) if v else np.zeros(0, bool) for k, v in flags.items()}
    inter = flag_arrays.pop("interact")
    res["interact"] = float(inter.mean()) if n else float("nan")
    res["ade_interact"] = float(e[inter].mean()) if inter.any() else float("nan")
    res["fde_interact"] = float(e[inter, -1].mean()) if inter.any() else float("nan")
    if cal_err:
        res.update(calibration_report(np.concatenate(cal_err), np.concatenate(cal_cov)))
    if "lost" in flag_arrays:
        lost = flag_arrays["lost"]
        chained = ~lost & (e < CHAIN_TOL_M).all(1)
        res["chained"] = float(chained.mean()) if n else float("nan")
        res["lost"] = float(lost.mean()) if n else float("nan")
        res["swapped"] = float((~lost & ~chained).mean()) if n else float("nan")
        if "crowded" in flag_arrays:
            swapped = ~lost & ~chained
            res["swapped_crowded"] = (float((swapped & flag_arrays["crowded"]).sum()
                                            / swapped.sum()) if swapped.any() else 0.0)
    for k, v in flag_arrays.items():
        if k not in res:
            res[k] = float(v.mean()) if n else float("nan")
    if not np.isfinite(e).all():
        raise ValueError(f"{label}: method produced non-finite predictions for eval agents")
    return res


def evaluate(method: Method, splits: Sequence[str] = SPLITS, root: str | Path | None = None,
             spec: RasterSpec = DEFAULT_SPEC) -> dict[str, dict[str, Any]]:
    """Score a method on the protocol windows of each split's test files, plus ``average``."""
    root_p = data_dir(root)
    out: dict[str, dict[str, Any]] = {}
    for split in splits:
        t0 = time.perf_counter()
        windows = windows_for_split(split, "test", root_p, protocol=True)
        out[split] = evaluate_windows(method, windows, spec, label=split)
        log.info("%s: %d windows, %d agents, ADE %.3f m, FDE %.3f m (%.1f s)", split,
                 out[split]["windows"], out[split]["agents"], out[split]["ade"],
                 out[split]["fde"], time.perf_counter() - t0)
    out["average"] = average(out)
    return out


def average(per_split: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean over splits of the float metrics; totals of ``windows`` and ``agents``."""
    rows = [v for k, v in per_split.items() if k != "average"]
    avg: dict[str, Any] = {}
    if not rows:
        return avg
    for k in rows[0]:
        vals = [r[k] for r in rows if k in r]
        if k in ("windows", "agents"):
            avg[k] = int(sum(vals))
        else:
            avg[k] = float(np.mean(vals))
    return avg


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """Fixed-width text table of :func:`evaluate`'s result."""
    base = ["ade", "fde", "ade_norm", "fde_norm"]
    extra = [k for k in next(iter(results.values()), {})
             if k not in (*base, "windows", "agents")]
    head = ["split", "windows", "agents", "ADE m", "FDE m", "ADE norm", "FDE norm", *extra]
    lines = ["  ".join(f"{h:>9}" for h in head)]
    for split, r in results.items():
        cells = [f"{split:>9}", f"{r['windows']:>9d}", f"{r['agents']:>9d}",
                 f"{r['ade']:>9.3f}", f"{r['fde']:>9.3f}", f"{r['ade_norm']:>9.4f}",
                 f"{r['fde_norm']:>9.4f}", *(f"{r.get(k, float('nan')):>9.4f}" for k in extra)]
        lines.append("  ".join(cells))
    return "\n".join(lines)


# --- CLI: `ssp eval` ------------------------------------------------------------------------


def measure_metrics(predictor: StagedPredictor, split: str, root: str | Path | None = None
                    ) -> dict[str, Any]:
    """ADE/FDE of an exported model (``predictor``, loaded from its directory): the split's
    test files, or the val files for ``all`` (recorded as the manifest's ``metrics``)."""
    method = ModelMethod(predictor, root)
    if pooled(split):  # the ETH/UCY val files (what ssp-all has always been scored on)
        windows = load_windows("all", "val", data_dir(root), protocol=True)
        res = evaluate_windows(method, windows, label="all/val")
        return {"val_files": res}
    return {"test": evaluate(method, [split], root)[split]}
