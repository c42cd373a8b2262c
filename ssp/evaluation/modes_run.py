"""A model's modes on the protocol windows, run as the service runs them: what the export
calibrates and scores, and what ``ssp eval --method model --modes`` re-measures.

:func:`collect_modes` sends every window's agents observed at the last step to the predictor
with ``modes=k`` (batches of windows, as :class:`ssp.evaluation.benchmark.ModelMethod`) and keeps
the protocol agents' mode sets, the read-out's own positions and covariances, the truth and the
interaction flags; :func:`measure_modes` scores them (:func:`ssp.evaluation.multimodal.
mode_metrics`) on a split's test files, or the val files for ``all``; the 6-mode scores with
the probabilities served for 6 modes (the predictor's :func:`ssp.evaluation.multimodal.retemper`
of the ``max_modes`` answer).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ssp.contracts.predictor import StagedPredictor, WindowInput
from ssp.core.constants import OBS_STEPS
from ssp.data.ethucy import data_dir
from ssp.data.semantics import load_view_mask
from ssp.data.windows import SceneWindow, load_windows, placement, pooled, windows_for_split
from ssp.evaluation.benchmark import interacting
from ssp.evaluation.multimodal import mode_metrics, retemper

KEYS = ("prob", "pos", "cov", "gt", "top", "top_cov", "interact", "obs")


def collect_modes(predictor: StagedPredictor, windows: list[SceneWindow], k: int,
                  root: str | Path | None = None, batch_size: int = 16) -> dict[str, np.ndarray]:
    """Per protocol agent of ``windows``: ``prob [A, k]``, ``pos [A, k, T, 2]``, ``cov [A, k,
    T, 3]`` (the served modes), ``gt [A, T, 2]``, ``top [A, T, 2]`` and ``top_cov [A, T, 3]``
    (the top-level answer), ``interact [A]`` and ``obs [A, T_obs, 2]``."""
    r = data_dir(root)
    masks: dict[str, Any] = {}
    uses_sem = bool(predictor.manifest.get("uses_semantics", False))
    parts: dict[str, list[np.ndarray]] = {key: [] for key in KEYS}
    for b0 in range(0, len(windows), batch_size):
        chunk = windows[b0:b0 + batch_size]
        items, used = [], []
        for w in chunk:
            has = np.isfinite(w.tracks[:, OBS_STEPS - 1]).all(-1)
            if uses_sem and w.view not in masks:
                masks[w.view] = load_view_mask(w.view)
            items.append(WindowInput(placement(w, r, predictor.spec), w.obs[has],
                                     masks.get(w.view), modes=k))
            used.append(has)
        out = predictor.predict(items)
        for w, has, wo in zip(chunk, used, out.windows, strict=True):
            ev = w.eval_mask[has]  # protocol agents are observed at the last step
            assert wo.modes is not None and wo.covariance_m2 is not None
            parts["prob"].append(wo.modes.probability[ev])
            parts["pos"].append(wo.modes.positions_m[ev])
            parts["cov"].append(wo.modes.covariance_m2[ev])
            parts["top"].append(wo.positions_m[ev])
            parts["top_cov"].append(wo.covariance_m2[ev])
            parts["gt"].append(w.fut[w.eval_mask])
            parts["obs"].append(w.obs[w.eval_mask])
            parts["interact"].append(interacting(w.tracks[:, OBS_STEPS - 1])[w.eval_mask])
    return {key: np.concatenate(v) for key, v in parts.items()}


def split_windows(split: str, root: str | Path | None = None) -> tuple[str, list[SceneWindow]]:
    """``(part, windows)`` a model of ``split`` is scored on: the test files' protocol windows,
    the val files' for ``all``."""
    if pooled(split):  # the ETH/UCY val files
        return "val_files", load_windows("all", "val", data_dir(root), protocol=True)
    return "test", windows_for_split(split, "test", data_dir(root), protocol=True)


def measure_modes(predictor: StagedPredictor, split: str, root: str | Path | None = None
                  ) -> dict[str, Any]:
    """``{"test" | "val_files": mode_metrics}`` of the model's ``max_modes`` modes (every
    best-of-k of :data:`ssp.evaluation.multimodal.REPORT_K` is a prefix of them)."""
    part, windows = split_windows(split, root)
    d = collect_modes(predictor, windows, predictor.max_modes, root)
    temps = getattr(predictor, "temperatures", None)
    k6 = min(6, predictor.max_modes)
    prob6 = (retemper(d["prob"], temps[-1], temps[k6 - 1], k6) if temps else None)
    res = mode_metrics(d["prob"], d["pos"], d["cov"], d["gt"], d["interact"], prob6)
    err = np.linalg.norm(d["top"] - d["gt"], axis=-1)
    res["top_level_ade"], res["top_level_fde"] = float(err.mean()), float(err[:, -1].mean())
    return {part: res}


def largest_difference(a: Any, b: Any) -> float:
    """The largest absolute difference between the numbers of two JSON-like trees (inf when
    their shapes differ)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return float("inf")
        return max([largest_difference(a[k], b[k]) for k in a] or [0.0])
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return float("inf")
        return max([largest_difference(x, y) for x, y in zip(a, b, strict=True)] or [0.0])
    if isinstance(a, bool | str) or isinstance(b, bool | str):
        return 0.0 if a == b else float("inf")
    return abs(float(a) - float(b))
