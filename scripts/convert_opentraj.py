"""Convert five OpenTraj datasets into the ETH/UCY format under ``data/opentraj``.

    PYTHONPATH=$PWD .venv/bin/python scripts/convert_opentraj.py \
        --opentraj /work/.mirror/crowdbotp+OpenTraj/repo

Reads the files straight out of a clone (bare or not) of crowdbotp/OpenTraj with ``git show``
(no file of it is copied), and for every dataset: converts positions to metres (scale or
homography, as stated in ``CONVERSIONS``), splits tracks at gaps longer than ``max_gap_s``,
resamples each piece linearly onto a 0.4 s grid (frame step 10), splits the data into train /
val / test (by recording, or by time with a 20-step gap between parts; a track cut at a part
boundary leaves each part with its own piece under its own id, so no track crosses parts;
Edinburgh's duplicated tracks are dropped), writes one four-column file per recording part
(``frame agent x y``, cm precision) and ``index.json``, checks the walking speeds
(:func:`ssp.data.opentraj.walking_speed`) and draws ``docs/opentraj/<dataset>.png`` (a few
tracks).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ssp.data.opentraj import DATASETS, FRAME_STEP, OPENTRAJ_DIR, STEP_S, walking_speed

ROOT = Path(__file__).resolve().parents[1]
GAP_STEPS = 20
Track = tuple[np.ndarray, np.ndarray]  # (t [n] s, xy [n, 2] m)

GC_H = np.array([[4.97412897e-02, -4.24730883e-02, 7.25543911e+01],
                 [1.45017874e-01, -3.35678711e-03, 7.97920970e+00],
                 [1.36068797e-03, -4.98339188e-05, 1.0]])
HERMES_FILES = {  # experiment -> part (split by recording)
    "Corridor-1D/uo-050-180-180": "train", "Corridor-1D/uo-145-180-180": "train",
    "Corridor-1D/uo-180-180-120": "train", "Corridor-2D/bo-360-075-075": "train",
    "Corridor-2D/bot-300-065-065": "train", "Corridor-2D/boa-300-065-105": "train",
    "Corridor-1D/uo-060-180-180": "val", "Corridor-2D/bo-360-050-050": "val",
    "Corridor-1D/uo-100-180-180": "test", "Corridor-2D/bo-360-090-090": "test",
}
EDINBURGH_DAYS = ("01Aug", "01Jul")
GC_SLICES_S = {"train": (0.0, 200.0), "val": (1000.0, 1050.0), "test": (2000.0, 2050.0)}


class Source:
    """Files of an OpenTraj clone, read with ``git show`` (bare repositories work)."""

    def __init__(self, repo: Path, rev: str = "HEAD") -> None:
        self.repo, self.rev = repo, rev

    def text(self, path: str) -> str:
        return subprocess.run(["git", "-C", str(self.repo), "show", f"{self.rev}:{path}"],
                              check=True, capture_output=True, text=True).stdout

    def listdir(self, path: str) -> list[str]:
        out = subprocess.run(["git", "-C", str(self.repo), "ls-tree", "--name-only",
                              f"{self.rev}:{path}"], check=True, capture_output=True,
                             text=True).stdout
        return sorted(out.split())

    def commit(self) -> str:
        return subprocess.run(["git", "-C", str(self.repo), "rev-parse", self.rev], check=True,
                              capture_output=True, text=True).stdout.strip()


def tracks_from_rows(rows: np.ndarray) -> list[Track]:
    """``rows [n, 4]`` (t s, id, x m, y m) -> one track per id, in time order, repeated times
    dropped (the first kept)."""
    out = []
    rows = rows[np.lexsort((rows[:, 0], rows[:, 1]))]
    for i in np.unique(rows[:, 1]):
        r = rows[rows[:, 1] == i]
        keep = np.r_[True, np.diff(r[:, 0]) > 0]
        out.append((r[keep, 0], r[keep, 2:4]))
    return out


def resample(tracks: list[Track], max_gap_s: float) -> list[tuple[int, np.ndarray]]:
    """Each track split at gaps over ``max_gap_s`` and linearly interpolated onto the 0.4 s grid:
    ``(first step, xy [n, 2])`` per piece of at least 2 grid points."""
    out = []
    for t, xy in tracks:
        cuts = np.nonzero(np.diff(t) > max_gap_s)[0] + 1
        for tt, pp in zip(np.split(t, cuts), np.split(xy, cuts), strict=True):
            k0, k1 = int(np.ceil(tt[0] / STEP_S - 1e-6)), int(np.floor(tt[-1] / STEP_S + 1e-6))
            if k1 - k0 < 1:
                continue
            g = np.arange(k0, k1 + 1) * STEP_S
            out.append((k0, np.stack([np.interp(g, tt, pp[:, 0]), np.interp(g, tt, pp[:, 1])], 1)))
    return out


def drop_duplicates(pieces: list[tuple[int, np.ndarray]], tol_m: float = 0.05
                    ) -> list[tuple[int, np.ndarray]]:
    """Pieces without the tracker's duplicates: a piece within ``tol_m`` of an earlier kept
    piece at a quarter or more of its steps is dropped (Edinburgh lists some targets twice)."""
    seen: dict[int, list[np.ndarray]] = {}
    out = []
    for k0, xy in sorted(pieces, key=lambda p: -len(p[1])):
        steps = k0 + np.arange(len(xy))
        dup = sum(any(np.linalg.norm(q - p) < tol_m for q in seen.get(int(k), ()))
                  for k, p in zip(steps, xy, strict=True))
        if dup * 4 >= len(xy):
            continue
        out.append((k0, xy))
        for k, p in zip(steps, xy, strict=True):
            seen.setdefault(int(k), []).append(p)
    return sorted(out, key=lambda p: p[0])


def cut(pieces: list[tuple[int, np.ndarray]], lo: int, hi: int) -> list[tuple[int, np.ndarray]]:
    """The parts of the pieces within steps ``[lo, hi)``."""
    out = []
    for k0, xy in pieces:
        a, b = max(lo, k0), min(hi, k0 + len(xy))
        if b - a >= 2:
            out.append((a, xy[a - k0:b - k0]))
    return out


def by_time(pieces: list[tuple[int, np.ndarray]], fractions: tuple[float, float] = (0.7, 0.85)
            ) -> dict[str, list[tuple[int, np.ndarray]]]:
    """Train / val / test by time: the first 70 %, the next 15 %, the last 15 % of the steps,
    :data:`GAP_STEPS` dropped before val and before test."""
    lo = min(k for k, _ in pieces)
    hi = max(k + len(x) for k, x in pieces)
    a, b = (lo + int(f * (hi - lo)) for f in fractions)
    return {"train": cut(pieces, lo, a), "val": cut(pieces, a + GAP_STEPS, b),
            "test": cut(pieces, b + GAP_STEPS, hi)}


def to_rows(pieces: list[tuple[int, np.ndarray]]) -> np.ndarray:
    """Pieces -> four-column rows (frame from 0, agent id from 1), sorted by frame then agent."""
    k_min = min(k for k, _ in pieces)
    rows = np.concatenate([np.c_[(k0 - k_min + np.arange(len(xy))) * FRAME_STEP,
                                 np.full(len(xy), i + 1), xy] for i, (k0, xy) in enumerate(pieces)])
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


# -- readers: each yields (recording name, part or None for "split by time", tracks) -----------

def read_edinburgh(src: Source) -> Iterator[tuple[str, str | None, list[Track]]]:
    """Informatics Forum: overhead camera, 24.7 mm per pixel, about 9 frames per second."""
    pat = re.compile(r"TRACK\.R(\d+)=\[(.*?)\]\];")
    for day in EDINBURGH_DAYS:
        rows = []
        for m in pat.finditer(src.text(f"datasets/Edinburgh/annotations/tracks.{day}.txt")):
            pts = np.array([[float(v) for v in p.split()] for p in
                            m.group(2).replace("[", "").replace("]", "").split(";") if p.strip()])
            rows.append(np.c_[pts[:, 2] / 9.0, np.full(len(pts), int(m.group(1))),
                              pts[:, :2] * 0.0247])
        yield day, None, tracks_from_rows(np.concatenate(rows))


def read_gc(src: Source) -> Iterator[tuple[str, str | None, list[Track]]]:
    """Grand Central: one file per person of (a, b, frame) triplets at 25 fps (annotated every
    20 frames); (b, a) mapped by the H.json homography and scaled by 0.8, as the toolkit does."""
    folder = "datasets/GC/Annotation"
    rows = []
    for i, name in enumerate(src.listdir(folder)):
        v = np.array(src.text(f"{folder}/{name}").split(), dtype=np.float64).reshape(-1, 3)
        p = np.c_[v[:, 1], v[:, 0], np.ones(len(v))] @ GC_H.T
        rows.append(np.c_[v[:, 2] / 25.0, np.full(len(v), i), p[:, :2] / p[:, 2:3] * 0.8])
    rows = np.concatenate(rows)
    for part, (a, b) in GC_SLICES_S.items():
        sel = rows[(rows[:, 0] >= a) & (rows[:, 0] < b)]
        yield "gc", part, tracks_from_rows(sel)


def read_wildtrack(src: Source) -> Iterator[tuple[str, str | None, list[Track]]]:
    """WILDTRACK: ground-plane grid position ids (480 x 1440, 2.5 cm, origin (-3, -9) m) every
    5th frame of 10 fps video (2 Hz)."""
    folder = "datasets/Wild-Track/annotations_positions"
    rows = []
    for name in src.listdir(folder):
        frame = int(name.split(".")[0])
        for a in json.loads(src.text(f"{folder}/{name}")):
            pid = int(a["positionID"])
            if pid < 0:
                continue
            rows.append([frame / 10.0, a["personID"], -3.0 + 0.025 * (pid % 480),
                         -9.0 + 0.025 * (pid // 480)])
    yield "wildtrack", None, tracks_from_rows(np.array(rows, dtype=np.float64))


def read_hermes(src: Source) -> Iterator[tuple[str, str | None, list[Track]]]:
    """HERMES (Juelich): ``id frame x y z`` in cm at 16 fps; kept experiments in HERMES_FILES."""
    for exp, part in HERMES_FILES.items():
        v = np.array(src.text(f"datasets/HERMES/{exp}.txt").split(), dtype=np.float64)
        v = v.reshape(-1, 5)
        yield exp.split("/")[1], part, tracks_from_rows(np.c_[v[:, 1] / 16.0, v[:, 0],
                                                              v[:, 2:4] / 100.0])


def read_citr(src: Source) -> Iterator[tuple[str, str | None, list[Track]]]:
    """CITR: one csv per pedestrian (``frame,id,x,y,type``, metres, 29.97 fps) per experiment;
    vehicles (``v*.csv``) left out; every fifth experiment to val, the one after it to test."""
    base = "datasets/CITR/data/trajectories"
    exps = [f"{g}/{e}" for g in src.listdir(base) for e in src.listdir(f"{base}/{g}")]
    for j, exp in enumerate(exps):
        rows = []
        for i, name in enumerate(f for f in src.listdir(f"{base}/{exp}") if f.startswith("p")):
            lines = src.text(f"{base}/{exp}/{name}").splitlines()[1:]
            v = np.array([ln.split(",")[:4] for ln in lines if ln], dtype=np.float64)
            rows.append(np.c_[v[:, 0] / 29.97, np.full(len(v), i), v[:, 2:4]])
        part = "val" if j % 5 == 3 else "test" if j % 5 == 4 else "train"
        yield exp.replace("/", "_"), part, tracks_from_rows(np.concatenate(rows))


# dataset -> (reader, max_gap_s, drop duplicated tracks)
READERS = {"edinburgh": (read_edinburgh, 1.2, True), "gc": (read_gc, 1.7, False),
           "wildtrack": (read_wildtrack, 1.1, False), "hermes": (read_hermes, 0.5, False),
           "citr": (read_citr, 0.5, False)}

CONVERSIONS = {
    "edinburgh": {
        "title": "Edinburgh Informatics Forum", "source": "datasets/Edinburgh/annotations",
        "conversion": "overhead camera, pixels x 0.0247 m (24.7 mm per pixel, the dataset's "
                      "README); time = frame / 9 (about 9 frames per second, the README)",
        "kept": "days 01Jul and 01Aug (01Sep is not in the clone), each split by time; a "
                "track within 5 cm of a longer one at a quarter of its steps or more (the tracker "
                "lists some targets twice) dropped",
        "licence": "University of Edinburgh Informatics Forum Pedestrian Database "
                   "(B. Majecka, 2009); no licence text in OpenTraj, cite the database"},
    "gc": {
        "title": "Grand Central Station (New York)", "source": "datasets/GC/Annotation",
        "conversion": "pixels mapped by the homography of datasets/GC/H.json and scaled by 0.8 "
                      "(as OpenTraj's loader); 25 fps video annotated every 20 frames (0.8 s), "
                      "linearly interpolated to 0.4 s",
        "kept": "three slices of the 4000 s: 0-200 s (train), 1000-1050 s (val), "
                "2000-2050 s (test)",
        "licence": "no licence is issued with this dataset (OpenTraj README); videos: Zhou et "
                   "al. CVPR 2011, trajectories: Yi et al. CVPR 2015"},
    "wildtrack": {
        "title": "WILDTRACK (EPFL)", "source": "datasets/Wild-Track/annotations_positions",
        "conversion": "positionID on the 480 x 1440 ground grid: x = -3 + 0.025 (id mod 480), "
                      "y = -9 + 0.025 floor(id / 480) (metres, the dataset's README); one "
                      "annotated frame per 0.5 s (frame / 10 s), linearly interpolated to 0.4 s",
        "kept": "all 400 annotated frames (200 s), split by time",
        "licence": "no information in OpenTraj; Chavdarova et al. 2018 (EPFL CVLab), cite it"},
    "hermes": {
        "title": "HERMES corridor and bottleneck experiments (FZ Juelich)",
        "source": "datasets/HERMES/Corridor-1D, Corridor-2D",
        "conversion": "cm / 100 (metres); 16 fps (frame / 16 s), linearly interpolated to 0.4 s",
        "kept": "10 of 51 experiments (HERMES_FILES of the script), split by experiment",
        "licence": "no information in OpenTraj; Juelich pedestrian dynamics data archive "
                   "(ped.fz-juelich.de/database), cite it"},
    "citr": {
        "title": "CITR (pedestrians and a golf cart, UC Berkeley / CITRIS)",
        "source": "datasets/CITR/data/trajectories",
        "conversion": "positions already in metres; 29.97 fps (frame / 29.97 s), linearly "
                      "interpolated to 0.4 s; vehicles left out",
        "kept": "all 38 experiments, pedestrians only, split by experiment",
        "licence": "no licence file in OpenTraj; Yang et al. IV 2019 (CITR), cite it"},
}


def write_part(name: str, rec: str, part: str, pieces: list, out: Path) -> tuple[str, int]:
    """One recording part's file; returns its path relative to the repository and its rows."""
    rows = to_rows(pieces)
    path = out / name / f"{rec}_{part}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    frame_id = rows[:, :2].astype(np.int64)
    with path.open("w") as f:
        for (fr, a), (x, y) in zip(frame_id, rows[:, 2:4], strict=True):
            f.write(f"{fr}\t{a}\t{x:.2f}\t{y:.2f}\n")
    return str(path.relative_to(ROOT)), len(rows)


def convert(name: str, src: Source, out: Path) -> dict:
    """Convert one dataset; returns its ``index.json`` entry."""
    reader, max_gap, dedupe = READERS[name]
    parts: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    stats = {"rows": 0, "tracks": 0}
    for rec, part, tracks in reader(src):
        pieces = resample(tracks, max_gap)
        if dedupe:
            pieces = drop_duplicates(pieces)
        split = {part: pieces} if part else by_time(pieces)
        for p, pcs in split.items():
            if not pcs:
                continue
            rel, n = write_part(name, rec, p, pcs, out)
            parts[p].append(rel)
            stats["rows"] += n
            stats["tracks"] += len(pcs)
    all_rows = []
    offset = 0
    for p in parts.values():
        for rel in p:
            r = np.loadtxt(ROOT / rel, ndmin=2)
            r[:, 1] += offset
            offset = int(r[:, 1].max()) + 1
            all_rows.append(r)
    stats["speed"] = walking_speed(np.concatenate(all_rows))
    stats["bytes"] = sum((ROOT / f).stat().st_size for p in parts.values() for f in p)
    return {**CONVERSIONS[name], "max_gap_s": max_gap, "parts": parts, "stats": stats}


def plot(name: str, entry: dict, out: Path, n_tracks: int = 12) -> None:
    """A few of the dataset's longest train tracks, in metres (a small PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = np.loadtxt(ROOT / entry["parts"]["train"][0], ndmin=2)
    ids, counts = np.unique(rows[:, 1], return_counts=True)
    fig, ax = plt.subplots(figsize=(4, 4), dpi=72)
    for a in ids[np.argsort(-counts)[:n_tracks]]:
        t = rows[rows[:, 1] == a]
        ax.plot(t[:, 2], t[:, 3], ".-", ms=2, lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{name}: {n_tracks} tracks, 0.4 s steps", fontsize=9)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"{name}.png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--opentraj", required=True, type=Path, help="a clone of crowdbotp/OpenTraj")
    ap.add_argument("--out", type=Path, default=OPENTRAJ_DIR)
    ap.add_argument("--plots", type=Path, default=ROOT / "docs" / "opentraj")
    ap.add_argument("--only", nargs="*", default=list(DATASETS), choices=DATASETS)
    args = ap.parse_args(argv)
    src = Source(args.opentraj)
    index_path = args.out / "index.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {"datasets": {}}
    index.update({"format": "frame agent x y (tab separated; metres; frame step 10 = 0.4 s)",
                  "opentraj_commit": src.commit(), "command": "scripts/convert_opentraj.py"})
    for name in args.only:
        for old in (args.out / name).glob("*.txt"):
            old.unlink()
        entry = convert(name, src, args.out)
        index["datasets"][name] = entry
        plot(name, entry, args.plots)
        print(name, json.dumps(entry["stats"]))
    index["datasets"] = {k: index["datasets"][k] for k in DATASETS if k in index["datasets"]}
    index_path.write_text(json.dumps(index, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
