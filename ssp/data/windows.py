"""ETH/UCY scene windows (Social-GAN protocol) for training and evaluation.

A trajectory file is turned once into a dense ``[frames, agents, 2]`` array (NaN where an agent
is not listed in a frame; frames are the file's *listed* frames in order, so consecutive listed
frames are consecutive 0.4 s steps, as in Social GAN). Windows are 20 consecutive listed frames
at stride 1, sliced from that array:

* ``protocol=True`` (evaluation): keep windows with at least 2 agents present in all 20 frames.
  These are the README's reference windows.
* ``protocol=False`` (training): keep windows with at least one agent present at the last
  observed step (index 7) that is listed at least once in the 12 future steps.

Every window carries all agents listed in at least one of its 20 frames (context agents are
needed for rasterising and for training targets); ``eval_mask`` marks the protocol agents (present
in all 20 steps), which are the only ones scored.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ssp.core.constants import OBS_STEPS, SEQ_LEN
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec, Window
from ssp.data import opentraj
from ssp.data.ethucy import (
    REPO_ROOT,
    SPLITS,
    data_dir,
    load_recording,
    load_splits,
    recording_name,
    recording_view,
    view_window,
)

log = logging.getLogger(__name__)

PARTS = ("train", "val", "test")


@dataclass
class SceneWindow:
    """One 20-step window of a recording.

    Attributes:
        recording: recording name, e.g. ``"biwi_eth"`` (``_train``/``_val`` suffix removed).
        file: trajectory file relative to the data directory, as in ``splits.json``.
        view: camera view the recording was filmed from (eth, hotel, zara, students).
        frame0: frame number of the window's first step.
        agent_ids: ``[M]`` int64 agent ids as in the file.
        tracks: ``[M, 20, 2]`` float64 world positions in metres, NaN where the agent is not
            listed at that step. Steps 0..7 are observed, 8..19 are the future.
        eval_mask: ``[M]`` bool, the agent is present in all 20 steps (protocol agent) and, in a
            tiled window, predicted from it.
        window: the raster window's placement, or None for the fixed window of ``view``.
        assigned: ``[M]`` bool, the agents predicted from this window (None: all of them);
            the others are context only (a tiled window's neighbours).
    """

    recording: str
    file: str
    view: str
    frame0: int
    agent_ids: np.ndarray
    tracks: np.ndarray
    eval_mask: np.ndarray
    window: Window | None = None
    assigned: np.ndarray | None = None

    @property
    def obs(self) -> np.ndarray:
        """``[M, 8, 2]`` observed positions (metres, NaN gaps)."""
        return self.tracks[:, :OBS_STEPS]

    @property
    def fut(self) -> np.ndarray:
        """``[M, 12, 2]`` future positions (metres, NaN gaps)."""
        return self.tracks[:, OBS_STEPS:]

    @property
    def n_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def n_eval(self) -> int:
        return int(self.eval_mask.sum())


@dataclass(frozen=True)
class _DenseFile:
    frames: np.ndarray  # [F] int64 listed frame numbers, sorted
    ids: np.ndarray  # [A] int64 agent ids, sorted
    xy: np.ndarray  # [F, A, 2] float64, NaN = not listed
    present: np.ndarray  # [F, A] bool


@lru_cache(maxsize=64)
def _dense_cached(path: str) -> _DenseFile:
    rows = load_recording(path)
    frames, fi = np.unique(rows[:, 0].astype(np.int64), return_inverse=True)
    ids, ai = np.unique(rows[:, 1].astype(np.int64), return_inverse=True)
    xy = np.full((len(frames), len(ids), 2), np.nan, dtype=np.float64)
    xy[fi, ai] = rows[:, 2:4]
    present = np.isfinite(xy).all(-1)
    for a in (frames, ids, xy, present):
        a.setflags(write=False)
    return _DenseFile(frames, ids, xy, present)


def _window_counts(present: np.ndarray, start: int, stop: int) -> np.ndarray:
    """``[W, A]`` number of steps each agent is listed in ``[s + start, s + stop)`` per window s."""
    c = np.concatenate([np.zeros((1, present.shape[1]), np.int32),
                        np.cumsum(present, axis=0, dtype=np.int32)])
    n_win = present.shape[0] - SEQ_LEN + 1
    s = np.arange(n_win)
    return c[s + stop] - c[s + start]


def placement(w: SceneWindow, root: str | Path | None = None, spec: RasterSpec = DEFAULT_SPEC
              ) -> Window:
    """The raster window ``w`` is drawn in: its own (a tiled window), else its view's."""
    return w.window if w.window is not None else view_window(w.view, root, spec)


def predicted(w: SceneWindow, rows: np.ndarray) -> np.ndarray:
    """``rows [M]`` bool restricted to the agents predicted from ``w`` (its ``assigned``)."""
    return rows if w.assigned is None else rows & w.assigned


def windows_for_file(rel_path: str, root: str | Path | None = None, protocol: bool = True
                     ) -> list[SceneWindow]:
    """All windows of one trajectory file, in frame order.

    Args:
        rel_path: file relative to the data directory (e.g. ``trajectories/biwi_eth.txt``).
        root: data directory (default: :func:`ssp.data.ethucy.data_dir`).
        protocol: True for the evaluation protocol, False for training windows (module doc).

    Returns:
        list of :class:`SceneWindow` (tracks are fresh writable copies).
    """
    root_p = data_dir(root)
    return _file_windows(root_p / rel_path, rel_path, recording_name(rel_path),
                         recording_view(rel_path, root_p), protocol)


def _file_windows(path: Path, rel_path: str, recording: str, view: str, protocol: bool,
                  contiguous: bool = False) -> list[SceneWindow]:
    """:func:`windows_for_file` of a file at ``path``; ``contiguous`` keeps only windows whose
    20 listed frames are 20 consecutive steps (no empty stretch of the recording inside)."""
    dense = _dense_cached(str(path.resolve()))
    n_frames = len(dense.frames)
    if n_frames < SEQ_LEN:
        return []
    counts = _window_counts(dense.present, 0, SEQ_LEN)  # [W, A]
    full = counts == SEQ_LEN
    listed = counts > 0
    if protocol:
        keep = full.sum(1) >= 2
    else:
        at_last = dense.present[OBS_STEPS - 1: OBS_STEPS - 1 + len(full)]  # [W, A]
        has_fut = _window_counts(dense.present, OBS_STEPS, SEQ_LEN) > 0
        keep = (at_last & has_fut).any(1)
    if contiguous:
        step = opentraj.FRAME_STEP
        keep &= (dense.frames[SEQ_LEN - 1:] - dense.frames[:len(keep)]) == (SEQ_LEN - 1) * step
    out: list[SceneWindow] = []
    for s in np.nonzero(keep)[0]:
        idx = np.nonzero(listed[s])[0]
        out.append(SceneWindow(
            recording=recording,
            file=rel_path,
            view=view,
            frame0=int(dense.frames[s]),
            agent_ids=dense.ids[idx].copy(),
            tracks=dense.xy[s:s + SEQ_LEN, idx].transpose(1, 0, 2).copy(),
            eval_mask=full[s, idx].copy(),
        ))
    return out


def windows_for_split(split: str, part: str = "test", root: str | Path | None = None,
                      protocol: bool = True) -> list[SceneWindow]:
    """Windows of all files of ``splits.json[split][part]``, file by file.

    Args:
        split: eth, hotel, univ, zara1 or zara2.
        part: train, val or test.
        protocol: see :func:`windows_for_file` (True: evaluation protocol, False: training).
    """
    if part not in PARTS:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")
    root_p = data_dir(root)
    splits = load_splits(root_p)
    if split not in splits:
        raise KeyError(f"unknown split {split!r}; known: {sorted(splits)}")
    out: list[SceneWindow] = []
    for rel in splits[split][part]:
        out.extend(windows_for_file(rel, root_p, protocol))
    log.debug("%s/%s: %d windows (protocol=%s)", split, part, len(out), protocol)
    return out


LODO_SPLITS = tuple(f"lodo-{d}" for d in opentraj.DATASETS)
#: ``all``: the ETH/UCY files; ``world``: plus every OpenTraj dataset; ``lodo-<d>``: without d.
TRAIN_SPLITS = (*SPLITS, "all", "world", *LODO_SPLITS)


def pooled(split: str) -> bool:
    """True for the splits trained on every ETH/UCY scene (``all``, ``world``, ``lodo-*``)."""
    return split in ("all", "world") or split in LODO_SPLITS


def opentraj_datasets(split: str) -> tuple[str, ...]:
    """The OpenTraj datasets a split trains on."""
    if split == "world":
        return opentraj.DATASETS
    if split in LODO_SPLITS:
        return tuple(d for d in opentraj.DATASETS if d != split[len("lodo-"):])
    return ()


def opentraj_windows(name: str, part: str, protocol: bool) -> list[SceneWindow]:
    """Tiled windows of one OpenTraj dataset's part (:func:`ssp.data.opentraj.tile_window`);
    ``recording`` is ``<dataset>/<file stem>``."""
    out: list[SceneWindow] = []
    for rel in opentraj.dataset_files(name, part):
        rec = f"{name}/{Path(rel).stem}"
        for w in _file_windows(REPO_ROOT / rel, rel, rec, opentraj.VIEW, protocol, True):
            out.extend(t for t in opentraj.tile_window(w)
                       if (t.eval_mask.sum() >= 1 if protocol else True))
    return out


def source_of(w: SceneWindow) -> str:
    """The dataset a window comes from: ``ethucy`` or the OpenTraj dataset's name."""
    return w.recording.split("/")[0] if w.view == opentraj.VIEW else "ethucy"


def split_files(split: str, part: str, root: Path | None = None) -> list[str]:
    """Files of a split part; ``all`` = union over the five splits' own recordings' train/val.

    For ``all`` (the production model) every recording's ``_train`` files are used for training
    and its ``_val`` files for selection; ``world`` and ``lodo-*`` add their OpenTraj datasets'
    files of the part (relative to the repository root).
    """
    splits = load_splits(root)
    if not pooled(split):
        return list(splits[split][part])
    files: set[str] = set()
    for s in SPLITS:
        files.update(splits[s][part])
    extra = [f for d in opentraj_datasets(split) for f in opentraj.dataset_files(d, part)]
    return sorted(files) + extra


def load_windows(split: str, part: str, root: Path | None, protocol: bool) -> list[SceneWindow]:
    if not pooled(split):
        return windows_for_split(split, part, root=root, protocol=protocol)
    out: list[SceneWindow] = []
    for f in split_files("all", part, root):
        out.extend(windows_for_file(f, root=root, protocol=protocol))
    for d in opentraj_datasets(split):
        out.extend(opentraj_windows(d, part, protocol))
    return out
