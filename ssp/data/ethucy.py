"""ETH/UCY dataset files: locating the data, reading recordings, splits, views and scene windows.

The data directory is an explicit argument, or :data:`DEFAULT_DATA_DIR`
(``../shared/datasets/ethucy`` relative to the repository root). The library reads no
environment variable: ``ssp``'s ``--data`` defaults to ``SSP_DATA`` (:mod:`ssp.commands.options`).
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from ssp.core.geometry import DEFAULT_SPEC, RasterSpec, Window

REPO_ROOT = Path(__file__).resolve().parents[2]
SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
VIEWS = ("eth", "hotel", "zara", "students")
#: The ETH/UCY directory when none is given.
DEFAULT_DATA_DIR = REPO_ROOT.parent / "shared" / "datasets" / "ethucy"


def data_dir(path: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the ETH/UCY directory (``path``, or :data:`DEFAULT_DATA_DIR` when None); raises
    if it holds no ``splits.json``."""
    if path is None:
        path = DEFAULT_DATA_DIR
    p = Path(path).expanduser().resolve()
    if not (p / "splits.json").is_file():
        raise FileNotFoundError(f"no ETH/UCY data at {p} (expected splits.json); "
                                "pass --data DIR or set SSP_DATA")
    return p


@lru_cache(maxsize=64)
def _load_recording_cached(path: str) -> np.ndarray:
    arr = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if arr.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 columns (frame, agent, x, y), got {arr.shape[1]}")
    arr.setflags(write=False)
    return arr


def load_recording(path: str | os.PathLike[str]) -> np.ndarray:
    """``[rows, 4]`` float64 (frame, agent_id, x, y) of one trajectory file (read-only, cached)."""
    return _load_recording_cached(str(Path(path).resolve()))


def load_splits(root: Path | None = None) -> dict[str, dict[str, list[str]]]:
    """``{split: {"train"|"val"|"test": [relative file paths]}}``."""
    root = data_dir(root)
    return json.loads((root / "splits.json").read_text())


def load_scenes(root: Path | None = None) -> dict:
    """The parsed ``scenes.json`` (views and recording -> view map)."""
    root = data_dir(root)
    return json.loads((root / "scenes.json").read_text())


def recording_name(rel_path: str) -> str:
    """``trajectories/crowds_zara01_train.txt`` -> ``crowds_zara01``."""
    stem = Path(rel_path).stem
    for suffix in ("_train", "_val"):
        if stem.endswith(suffix):
            return stem[: -len(suffix)]
    return stem


def recording_view(rel_path: str, root: Path | None = None) -> str:
    """The camera view (eth, hotel, zara, students) a trajectory file was filmed from."""
    return load_scenes(root)["recording_view"][recording_name(rel_path)]


@lru_cache(maxsize=16)
def _view_window_cached(view: str, root: str, spec: RasterSpec) -> Window:
    scenes = load_scenes(Path(root))
    recs = [r for r, v in scenes["recording_view"].items() if v == view]
    if not recs:
        raise KeyError(f"unknown view {view!r}")
    pts = np.concatenate([load_recording(Path(root) / "trajectories" / f"{r}.txt")[:, 2:4]
                          for r in recs])
    c = (pts.min(0) + pts.max(0)) / 2.0
    # Round the centre to whole pixels so window pixels are stable across data re-exports.
    c = np.round(c / spec.resolution) * spec.resolution
    return Window.centered(c, spec)


def view_window(view: str, root: Path | None = None, spec: RasterSpec = DEFAULT_SPEC) -> Window:
    """The fixed raster window of a view: centred on the bounding box of all its recordings.

    Every recording of ETH/UCY fits in one 25.6 m window, so a view's scene map, its training
    windows and its evaluation windows all share this placement.
    """
    return _view_window_cached(view, str(data_dir(root)), spec)
