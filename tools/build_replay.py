"""Build the recordings that the live page (``GET /demo``) replays, shipped with the scene bundles.

Usage (from the repository root, ``SSP_DATA`` pointing at the ETH/UCY directory)::

    python tools/build_replay.py                      # all bundles of model_store/scenes
    python tools/build_replay.py --scenes eth --frames 200
    python tools/build_replay.py --check              # fail if a shipped file differs

For each scene bundle ``model_store/scenes/<id>/`` it takes the recordings filmed from the
bundle's view (the dataset's ``scenes.json``), picks the stretch of ``--frames`` consecutive
listed frames with the most agent positions over all of them (so the page shows a busy scene),
and writes ``replay.json`` beside ``scene.json``::

    {"format": 1, "scene_id": "eth", "view": "eth", "recording": "biwi_eth",
     "source": "trajectories/biwi_eth.txt", "step_s": 0.4,
     "frames": [<the recording's frame numbers, one per step>],
     "tracks": [{"id": "171", "start": 0, "xy": [[x, y] | null, ...]}, ...]}

``xy[k]`` is the agent's position (metres, world frame of the bundle's window, 2 decimals) at step
``start + k`` of the stretch, ``null`` where the recording does not list it. The file is kept under
``--max-bytes`` by shortening the stretch. The output is deterministic (``--check`` rebuilds and
compares byte for byte).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from ssp.data.ethucy import data_dir, load_recording, load_scenes  # noqa: E402
from ssp.data.semantics import list_scene_bundles  # noqa: E402

REPLAY_FILE = "replay.json"
FORMAT = 1
STEP_S = 0.4
DEFAULT_FRAMES = 300
DEFAULT_MAX_BYTES = 280_000
MIN_FRAMES = 40


def dense(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``frame, id, x, y`` -> ``(frames [F], ids [A], xy [F, A, 2])`` (NaN = not listed)."""
    frames, fi = np.unique(rows[:, 0].astype(np.int64), return_inverse=True)
    ids, ai = np.unique(rows[:, 1].astype(np.int64), return_inverse=True)
    xy = np.full((len(frames), len(ids), 2), np.nan)
    xy[fi, ai] = rows[:, 2:4]
    return frames, ids, xy


def busiest_start(present: np.ndarray, n_frames: int) -> tuple[int, int]:
    """``(start, count)``: the first stretch of ``n_frames`` steps with the most positions."""
    per_frame = present.sum(1)
    c = np.concatenate([[0], np.cumsum(per_frame)])
    n = min(n_frames, len(per_frame))
    sums = c[n:] - c[:-n]
    start = int(np.argmax(sums))  # the first maximum
    return start, int(sums[start])


def view_recordings(view: str, root: Path) -> list[str]:
    """The recordings filmed from ``view``, sorted."""
    return sorted(r for r, v in load_scenes(root)["recording_view"].items() if v == view)


def build_replay(scene_id: str, view: str, root: Path, n_frames: int = DEFAULT_FRAMES) -> dict:
    """The replay of ``scene_id``: the busiest stretch among the view's recordings."""
    best: tuple[int, str, int] | None = None  # (count, recording, start)
    for rec in view_recordings(view, root):
        _, _, xy = dense(load_recording(root / "trajectories" / f"{rec}.txt"))
        start, count = busiest_start(np.isfinite(xy).all(-1), n_frames)
        if best is None or count > best[0]:
            best = (count, rec, start)
    if best is None:
        raise KeyError(f"no recording of view {view!r}")
    _, rec, start = best
    frames, ids, xy = dense(load_recording(root / "trajectories" / f"{rec}.txt"))
    seg = slice(start, start + n_frames)
    return {"format": FORMAT, "scene_id": scene_id, "view": view, "recording": rec,
            "source": f"trajectories/{rec}.txt", "step_s": STEP_S,
            "frames": [int(f) for f in frames[seg]],
            "tracks": _tracks(ids, xy[seg])}


def _tracks(ids: np.ndarray, xy: np.ndarray) -> list[dict]:
    """One entry per agent listed in the stretch ``xy [F, A, 2]``, by first step then id."""
    present = np.isfinite(xy).all(-1)
    out = []
    for a in np.nonzero(present.any(0))[0]:
        steps = np.nonzero(present[:, a])[0]
        first, last = int(steps[0]), int(steps[-1])
        pts = [[round(float(x), 2), round(float(y), 2)] if ok else None
               for (x, y), ok in zip(xy[first:last + 1, a], present[first:last + 1, a],
                                     strict=True)]
        out.append({"id": str(int(ids[a])), "start": first, "xy": pts})
    out.sort(key=lambda t: (t["start"], int(t["id"])))
    return out


def encode(replay: dict) -> str:
    """Compact JSON, one track per line (small, and diffs stay readable)."""
    head = {k: v for k, v in replay.items() if k != "tracks"}
    body = json.dumps(head, separators=(",", ":"))[:-1]
    tracks = ",\n".join(json.dumps(t, separators=(",", ":")) for t in replay["tracks"])
    return f'{body},"tracks":[\n{tracks}\n]}}\n'


def build_scene(scene_id: str, view: str, root: Path, n_frames: int, max_bytes: int) -> str:
    """The encoded replay of ``scene_id``, shortened until it fits ``max_bytes``."""
    n = n_frames
    while True:
        text = encode(build_replay(scene_id, view, root, n))
        if len(text.encode()) <= max_bytes or n <= MIN_FRAMES:
            return text
        n = max(MIN_FRAMES, int(n * 0.9))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=Path("model_store"))
    ap.add_argument("--data", type=Path, default=None, help="ETH/UCY directory (SSP_DATA)")
    ap.add_argument("--scenes", nargs="*", default=None, help="scene ids (default: all)")
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    ap.add_argument("--max-bytes", type=int, default=DEFAULT_MAX_BYTES)
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args(argv)
    root = data_dir(args.data)
    bad = 0
    for b in list_scene_bundles(args.store):
        if args.scenes and b.scene_id not in args.scenes:
            continue
        text = build_scene(b.scene_id, b.view, root, args.frames, args.max_bytes)
        path = args.store / "scenes" / b.scene_id / REPLAY_FILE
        if args.check:
            same = path.is_file() and path.read_text() == text
            bad += not same
            print(f"{path}: {'up to date' if same else 'DIFFERS'}")
            continue
        path.write_text(text)
        rep = json.loads(text)
        print(f"{path}: {rep['recording']} frames {rep['frames'][0]}..{rep['frames'][-1]} "
              f"({len(rep['frames'])} steps, {len(rep['tracks'])} agents, {len(text) // 1000} kB)")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
