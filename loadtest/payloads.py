"""Request bodies for the load test and the stage benchmark: real ETH/UCY observation windows.

Agents come from the protocol windows (:func:`ssp.data.windows.windows_for_split`,
``protocol=True``) of
the test files of the five leave-one-out splits (every recording once), keeping the agents that
are observed at all 8 steps. An agent count a single real window holds (up to 73, in univ) is
served from one real window; bigger counts combine several real windows, each moved by a random
offset. Every agent's 8 positions lie inside a ``box_m`` square (19 m by default): the service
keeps a 3 m margin inside its 25.6 m window, so agents spread over more than 19.6 m would be
split over several windows, and the sweep must measure one window whatever the agent count.

No locust import here (tests and ``bench/`` use this module).
"""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any

import numpy as np

BOX_M = 19.0
OBS_STEPS = 8
DEFAULT_CENTRE = (0.0, 0.0)


@lru_cache(maxsize=4)
def real_windows(root: str | None = None) -> tuple[np.ndarray, ...]:
    """Per protocol test window (all five splits, in split then frame order), the ``[M, 8, 2]``
    observed tracks (metres) of its agents with all 8 steps observed (M >= 1)."""
    from ssp.data.ethucy import SPLITS
    from ssp.data.windows import windows_for_split

    out: list[np.ndarray] = []
    for split in SPLITS:
        for w in windows_for_split(split, "test", root=root, protocol=True):
            full = np.isfinite(w.obs).all((1, 2))
            if full.any():
                out.append(np.ascontiguousarray(w.obs[full]))
    return tuple(out)


def _fit(tracks: np.ndarray, half: float) -> np.ndarray:
    """Agents (rows) whose 8 positions all lie in ``[-half, half]^2``."""
    return (np.abs(tracks) <= half).all((1, 2))


def build_agents(n: int, seed: int = 0, box_m: float = BOX_M,
                 centre: tuple[float, float] = DEFAULT_CENTRE,
                 windows: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """``[n, 8, 2]`` real observed tracks (metres), all inside a ``box_m`` square at ``centre``.

    ``n`` up to the largest real window: the first real window (in a seeded order) holding ``n``
    agents that fit once the window is centred on its agents' bounding box. Beyond: real windows
    in the seeded order, each centred and moved by a random offset that keeps it in the box;
    agents that do not fit are dropped; the last window is cut at ``n``.

    Raises:
        ValueError: ``n < 1`` or no data.
    """
    if n < 1:
        raise ValueError(f"agent count must be >= 1, got {n}")
    pool = windows if windows is not None else real_windows()
    if not pool:
        raise ValueError("no real windows")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(pool))
    half = box_m / 2.0
    centred: list[np.ndarray] = []
    for k in order:
        tr = pool[k]
        pts = tr.reshape(-1, 2)
        c = (pts.min(0) + pts.max(0)) / 2.0
        centred.append(tr - c)
    for tr in centred:  # one real window is enough
        fit = tr[_fit(tr, half)]
        if len(fit) >= n:
            return fit[:n] + np.asarray(centre, dtype=np.float64)
    parts: list[np.ndarray] = []
    have = 0
    while have < n:
        before = have
        for tr in centred:
            span = np.abs(tr).reshape(-1, 2).max(0)  # half extent per axis
            room = np.maximum(half - span, 0.0)
            moved = tr + rng.uniform(-room, room)
            fit = moved[_fit(moved, half)]
            if len(fit) == 0:
                continue
            fit = fit[: n - have]
            parts.append(fit)
            have += len(fit)
            if have >= n:
                break
        if have == before:
            raise ValueError(f"no real agent fits in a {box_m} m box")
    return np.concatenate(parts) + np.asarray(centre, dtype=np.float64)


def request_body(n: int, model: str | None = None, seed: int = 0, box_m: float = BOX_M,
                 windows: tuple[np.ndarray, ...] | None = None) -> dict[str, Any]:
    """A ``POST /predict`` body with one scene of ``n`` real agents (ids ``"0".."n-1"``,
    positions rounded to the millimetre), for ``model`` (None: the service's default)."""
    tracks = build_agents(n, seed=seed, box_m=box_m, windows=windows)
    pos = np.round(tracks, 3).tolist()
    body: dict[str, Any] = {"scenes": [{"agents": [{"id": str(i), "positions": p}
                                                   for i, p in enumerate(pos)]}]}
    if model:
        body["model"] = model
    return body


def encode(body: dict[str, Any]) -> bytes:
    """Compact JSON bytes of a body."""
    return json.dumps(body, separators=(",", ":")).encode()


def binary_infer_body(n: int, seed: int = 0, box_m: float = BOX_M,
                      windows: tuple[np.ndarray, ...] | None = None) -> tuple[bytes, int]:
    """A ``POST /v2/models/{name}/infer`` body with the same ``n`` agents as
    :func:`request_body` (positions FP32 ``[n, 8, 2]`` metres, rounded to the millimetre) as
    binary tensor data, every output asked for as binary: ``(body, header_length)``, the
    length to send as ``Inference-Header-Content-Length``."""
    tracks = np.round(build_agents(n, seed=seed, box_m=box_m, windows=windows), 3)
    blob = np.ascontiguousarray(tracks, dtype="<f4").tobytes()
    head = {"inputs": [{"name": "positions", "datatype": "FP32", "shape": list(tracks.shape),
                        "parameters": {"binary_data_size": len(blob)}}],
            "parameters": {"binary_data_output": True}}
    raw = json.dumps(head, separators=(",", ":")).encode()
    return raw + blob, len(raw)
