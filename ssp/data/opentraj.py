"""The OpenTraj datasets converted into the repository (``data/opentraj``): their index, the
walking-speed check and their scene windows.

``scripts/convert_opentraj.py`` writes every dataset (Edinburgh, GC, WILDTRACK, HERMES, CITR) in
the ETH/UCY four-column format (frame, agent, x, y; metres; 0.4 s steps, frame step 10) as
separate train / val / test files, and ``data/opentraj/index.json`` lists them with the
conversion of each dataset.

Unlike ETH/UCY these scenes have no map and may be larger than one 25.6 m raster, so their
windows are placed the way the service places them for a request without a ``scene_id``
(:func:`ssp.core.tiling.plan_windows` over the agents' last observed positions): a 20-step window
of a recording becomes one :class:`ssp.data.windows.SceneWindow` per raster window of that plan,
carrying its placement (``window``), its agents (the assigned ones and the neighbours whose
history touches it) and ``assigned`` (the agents predicted, and scored, from it).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from ssp.core.constants import OBS_STEPS
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.core.tiling import DEFAULT_MARGIN_M, plan_windows, window_members
from ssp.data.ethucy import REPO_ROOT, load_recording

#: The converted datasets' directory (committed).
OPENTRAJ_DIR = REPO_ROOT / "data" / "opentraj"
#: The datasets, in table order.
DATASETS = ("edinburgh", "gc", "wildtrack", "hermes", "citr")
#: The camera "view" of every OpenTraj window: no scene map, no fixed placement.
VIEW = "opentraj"
FRAME_STEP = 10
STEP_S = 0.4
#: A track whose median step speed is below this (m/s) stands rather than walks.
STANDING_M_S = 0.3


@lru_cache(maxsize=4)
def _index_cached(root: str) -> dict:
    return json.loads((Path(root) / "index.json").read_text())


def load_index(root: Path | None = None) -> dict:
    """``index.json`` of the converted datasets (``{"datasets": {name: {...}}}``)."""
    return _index_cached(str(Path(root or OPENTRAJ_DIR).resolve()))


def dataset_files(name: str, part: str, root: Path | None = None) -> list[str]:
    """Files of one dataset's part, relative to the repository root."""
    ds = load_index(root)["datasets"]
    if name not in ds:
        raise KeyError(f"unknown OpenTraj dataset {name!r}; known: {sorted(ds)}")
    return list(ds[name]["parts"][part])


def track_speeds(rows: np.ndarray) -> list[np.ndarray]:
    """Per agent of a four-column file: its step speeds (m/s) between consecutive frames."""
    out = []
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    r = rows[order]
    starts = np.nonzero(np.r_[True, r[1:, 1] != r[:-1, 1]])[0]
    for a, b in zip(starts, np.r_[starts[1:], len(r)], strict=True):
        t = r[a:b]
        ok = np.diff(t[:, 0]) == FRAME_STEP
        d = np.linalg.norm(np.diff(t[:, 2:4], axis=0), axis=1)[ok] / STEP_S
        if len(d):
            out.append(d)
    return out


def walking_speed(rows: np.ndarray, min_steps: int = 8) -> dict[str, float]:
    """The walking-speed check of a converted file (or of several files' rows stacked, agents
    distinct): per track of at least ``min_steps`` steps its median step speed; tracks below
    :data:`STANDING_M_S` count as standing. Returns the median over the walking tracks
    (``median_m_s``), their number and the standing share."""
    med = np.array([np.median(s) for s in track_speeds(rows) if len(s) >= min_steps])
    walk = med[med >= STANDING_M_S]
    return {"median_m_s": float(np.median(walk)) if len(walk) else float("nan"),
            "tracks": int(len(walk)), "standing_share": float(1 - len(walk) / max(len(med), 1))}


def tile_window(w, spec: RasterSpec = DEFAULT_SPEC, margin_m: float = DEFAULT_MARGIN_M) -> list:
    """One 20-step window of an OpenTraj recording as the service would tile it: one
    :class:`~ssp.data.windows.SceneWindow` per raster window of
    :func:`ssp.core.tiling.plan_windows` over the last observed positions of the agents seen
    there (those not seen at the last step are context only, and go to every tile they touch)."""
    from dataclasses import replace

    last = w.tracks[:, OBS_STEPS - 1]
    now = np.isfinite(last).all(-1)
    if not now.any():
        return []
    plan = plan_windows(last[now], spec, margin_m)
    idx_now = np.nonzero(now)[0]
    obs = w.tracks[:, :OBS_STEPS]
    out = []
    for k, win in enumerate(plan.windows):
        assigned = np.zeros(len(now), bool)
        assigned[idx_now[plan.assign == k]] = True
        members = window_members(win, obs, assigned)
        out.append(replace(w, agent_ids=w.agent_ids[members], tracks=w.tracks[members],
                           eval_mask=w.eval_mask[members] & assigned[members], window=win,
                           assigned=assigned[members]))
    return out


def recording_rows(rel_path: str) -> np.ndarray:
    """The rows of one converted file (``rel_path`` relative to the repository root)."""
    return load_recording(REPO_ROOT / rel_path)
