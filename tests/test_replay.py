"""The replay recordings shipped with the scene bundles (tools/build_replay.py, GET /demo)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from script_modules import load_script

from ssp.data.ethucy import load_recording
from ssp.data.semantics import list_scene_bundles

REPO = Path(__file__).resolve().parents[1]
build_replay = load_script("tools/build_replay.py")
REPLAY_FILE, build_scene = build_replay.REPLAY_FILE, build_replay.build_scene
busiest_start, encode = build_replay.busiest_start, build_replay.encode
STORE = REPO / "model_store"
BUNDLES = {b.scene_id: b for b in list_scene_bundles(STORE)}


def test_every_scene_bundle_ships_a_replay() -> None:
    assert set(BUNDLES) == {"eth", "hotel", "students", "zara"}
    for sid in BUNDLES:
        path = STORE / "scenes" / sid / REPLAY_FILE
        assert path.is_file(), path
        assert path.stat().st_size < 300_000, path  # the page loads it at once


@pytest.mark.parametrize("scene_id", sorted(BUNDLES))
def test_shipped_replay_is_what_the_script_builds(scene_id: str, data_root: Path) -> None:
    b = BUNDLES[scene_id]
    text = build_scene(scene_id, b.view, data_root, 300, 280_000)
    assert (STORE / "scenes" / scene_id / REPLAY_FILE).read_text() == text, (
        "stale replay: run tools/build_replay.py")


@pytest.mark.parametrize("scene_id", sorted(BUNDLES))
def test_replay_is_the_recording(scene_id: str, data_root: Path) -> None:
    """Every point is the recording's, every listed point of the stretch is there, and all of
    them lie in the bundle's window (the frame the page draws the map in)."""
    b = BUNDLES[scene_id]
    rep = json.loads((STORE / "scenes" / scene_id / REPLAY_FILE).read_text())
    assert rep["scene_id"] == scene_id and rep["view"] == b.view and rep["step_s"] == 0.4
    frames = rep["frames"]
    assert len(frames) >= 200
    rows = load_recording(data_root / rep["source"])
    listed = np.unique(rows[:, 0]).astype(int)
    i0 = int(np.searchsorted(listed, frames[0]))
    assert frames == listed[i0:i0 + len(frames)].tolist()  # consecutive listed frames
    truth = {(int(f), str(int(a))): (x, y) for f, a, x, y in rows
             if frames[0] <= f <= frames[-1]}
    got: dict[tuple[int, str], tuple[float, float]] = {}
    for t in rep["tracks"]:
        assert t["xy"][0] is not None and t["xy"][-1] is not None
        for k, p in enumerate(t["xy"]):
            if p is not None:
                got[(frames[t["start"] + k], t["id"])] = tuple(p)
    assert got.keys() == truth.keys()
    err = np.array([np.subtract(got[k], truth[k]) for k in truth])
    assert np.abs(err).max() <= 0.005 + 1e-9
    pts = np.array(list(got.values()))
    assert b.window.contains(pts).all()
    per_frame = np.bincount([frames.index(f) for f, _ in got], minlength=len(frames))
    assert per_frame.min() >= 1  # every step has somebody to predict


def test_busiest_start_picks_the_first_busiest_stretch() -> None:
    present = np.zeros((10, 3), bool)
    present[2:5, 0] = True
    present[6:9, :2] = True  # 6 positions in steps 6..8
    present[3, 1] = True
    assert busiest_start(present, 3) == (6, 6)
    assert busiest_start(present, 20) == (0, 10)  # longer than the recording: all of it


def test_encode_round_trips() -> None:
    rep = {"format": 1, "frames": [10, 20], "tracks": [{"id": "1", "start": 0,
                                                        "xy": [[1.5, -2.25], None]}]}
    assert json.loads(encode(rep)) == rep
