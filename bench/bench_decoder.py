"""Decoder benchmark: decode time against agent count, field mode and ED mode.

    python bench/bench_decoder.py [--agents 1,4,21,64,256,1024] [--repeats 30]
                                  [--noise 0.1] [--compare REV] [--cv-threads N] [--clock cpu]
                                  [--stat min] [--model DIR [--split zara1] [--windows 40]]

Agents as in ``bench_core.py`` (uniform starts in one 25.6 m window, straight walks at
0.5-1.5 m/s); their true futures are encoded into fields
(:func:`ssp.models.ssp.fields.encode_targets`)
and, with ``--noise S``, the offsets get Gaussian noise of S cells and the confidences are
scaled by U(0.6, 1), so that votes spread as a trained model's do. Prints the median decode
time in ms as a markdown table, for the settings in :data:`CONFIGS`.

``--compare REV`` also times the decoder as of git revision REV (e.g. ``HEAD``), loaded
as a separate module, interleaved with the current one call by call (so both see the same
machine load), and adds a speed-up column. ``--cv-threads`` sets ``cv2.setNumThreads`` (the
default leaves OpenCV's own choice). ``--clock cpu`` measures the calling thread's CPU time
(``time.thread_time``) instead of wall time: with ``--cv-threads 1`` (all work then runs in
that thread) it estimates single-core time on an idle machine while other jobs load the CPU;
``--stat min`` reports the fastest call instead of the median (the least disturbed one).

``--model DIR`` instead times the decode of a trained model's own fields: the model runs once on
every 15th protocol test window of ``--split`` (up to ``--windows``; needs the ETH/UCY data),
and the table gives the mean decode ms per window (of the per-window medians) and the agents.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
from common import walker_tracks as tracks

from ssp.models.ssp import decoder as current
from ssp.models.ssp.fields import encode_targets

ROOT = Path(__file__).resolve().parents[1]
# the decoder settings timed: field mode as by default (gate 4 px: snap to H-map peaks), field
# mode with gate 0 (no H map; what every shipped model uses), the paper's ED baseline
CONFIGS = {"field": {"mode": "field"}, "field gate 0": {"mode": "field", "gate_px": 0.0},
           "ED": {"mode": "ed"}}


def fields(px: np.ndarray, noise: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Oracle fields of the tracks' future, optionally perturbed like a model's output."""
    loc, assoc = encode_targets(px[:, 7] / 4, px[:, 8:] / 4)
    if noise > 0:
        rng = np.random.default_rng(seed)
        for f, n_vec in ((loc, 1), (assoc, 2)):
            on = f[:, -1] > 0
            f[:, : 2 * n_vec] += (rng.normal(0, noise, f[:, : 2 * n_vec].shape)
                                  * on[:, None]).astype(np.float32)
            f[:, -1] *= rng.uniform(0.6, 1.0, f[:, -1].shape).astype(np.float32)
    return loc, assoc


#: Where the decoder lived: the package (relative imports inside), then the earlier modules.
DECODER_PATHS = ("ssp/models/ssp/decoder", "ssp/models/ssp/decoder.py", "ssp/decoder.py")


def load_revision(rev: str) -> ModuleType:
    """The decoder (package ``ssp/models/ssp/decoder/``, or the single module it was before)
    as of git revision ``rev``, imported as module ``decoder_<rev>``."""
    tmp = Path(tempfile.mkdtemp())
    for src in DECODER_PATHS:
        listing = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev, "--", src],
                                 cwd=ROOT, check=True, capture_output=True, text=True).stdout
        files = [f for f in listing.split() if f.endswith(".py")]
        if files:
            break
    else:
        raise SystemExit(f"no decoder at revision {rev}")
    for f in files:
        dst = tmp / Path(f).relative_to(Path(src).parent)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(subprocess.run(["git", "show", f"{rev}:{f}"], cwd=ROOT, check=True,
                                      capture_output=True, text=True).stdout)
    path = tmp / Path(src).name
    spec = (importlib.util.spec_from_file_location(
        f"decoder_{rev}", path / "__init__.py", submodule_search_locations=[str(path)])
        if path.is_dir() else importlib.util.spec_from_file_location(f"decoder_{rev}", path))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def time_calls(fns: list, repeats: int, clock=time.perf_counter, stat=statistics.median
               ) -> list[float]:
    """``stat`` (median) of the ms of each function, calls interleaved (one warm-up each)."""
    for fn in fns:
        fn()
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = clock()
            fn()
            ts[i].append((clock() - t0) * 1e3)
    return [stat(t) for t in ts]


def model_fields(model: str, split: str, n_windows: int
                 ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(loc, assoc, last_px, prev_px)`` of a model's forward pass on protocol windows."""
    from ssp.contracts.predictor import WindowInput
    from ssp.core.constants import OBS_STEPS
    from ssp.core.tracks import last_two
    from ssp.data.ethucy import view_window
    from ssp.data.windows import windows_for_split
    from ssp.models.ssp.predictor import FieldPredictor

    pred = FieldPredictor.load(model)
    out = []
    for w in windows_for_split(split, "test", protocol=True)[::15][:n_windows]:
        has = np.isfinite(w.tracks[:, OBS_STEPS - 1]).all(-1)
        item = WindowInput(view_window(w.view, spec=pred.spec), w.obs[has])
        loc, assoc = pred.forward(*pred.rasterise([item]))
        last, prev = last_two(item.window.world_to_pixel(item.tracks_m))
        out.append((loc[0], assoc[0], last, prev))
    return out


def main_model(args: argparse.Namespace, mods: list[ModuleType], clock, stat) -> None:
    data = model_fields(args.model, args.split, args.windows)
    per_window = [time_calls([functools.partial(m.decode, *d) for m in mods], args.repeats,
                             clock, stat) for d in data]
    ms = np.mean(per_window, axis=0)
    agents = [len(d[2]) for d in data]
    print(f"{args.model} on {len(data)} {args.split} windows, {min(agents)}-{max(agents)} "
          f"agents (mean {np.mean(agents):.1f}); {args.stat} of {args.repeats}, {args.clock} "
          f"clock, cv2 threads {cv2.getNumThreads()}\n")
    cols = ["decode ms / window"] + ([f"@{args.compare}", "speed-up"] if args.compare else [])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    row = [f"{t:.2f}" for t in ms] + ([f"{ms[1] / ms[0]:.1f}x"] if len(ms) == 2 else [])
    print("| " + " | ".join(row) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="1,4,21,64,256,1024")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--noise", type=float, default=0.0, help="offset noise (cells)")
    ap.add_argument("--compare", default=None, metavar="REV",
                    help="also time ssp/models/ssp/decoder.py of this git revision")
    ap.add_argument("--cv-threads", type=int, default=None)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--stat", choices=("median", "min"), default="median")
    ap.add_argument("--model", default=None, help="time the decode of this model's fields")
    ap.add_argument("--split", default="zara1")
    ap.add_argument("--windows", type=int, default=40)
    args = ap.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.thread_time
    stat = statistics.median if args.stat == "median" else min
    if args.cv_threads is not None:
        cv2.setNumThreads(args.cv_threads)
    mods = [current] + ([load_revision(args.compare)] if args.compare else [])
    if args.model:
        main_model(args, mods, clock, stat)
        return
    print(f"decode ms, {args.stat} of {args.repeats}, {args.clock} clock, cv2 threads "
          f"{cv2.getNumThreads()}, noise {args.noise} cells\n")
    cols = ["agents"]
    for name in CONFIGS:
        cols += [f"{name} ms"] + ([f"{name} ms @{args.compare}", "speed-up"] if args.compare
                                  else [])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for n in [int(a) for a in args.agents.split(",")]:
        px = tracks(n)
        loc, assoc = fields(px, args.noise)
        row = [str(n)]
        for kw in CONFIGS.values():
            fns = [functools.partial(m.decode, loc, assoc, px[:, 7], px[:, 6],
                                     cfg=m.DecoderConfig(**kw)) for m in mods]
            ms = time_calls(fns, args.repeats, clock, stat)
            row += [f"{t:.2f}" for t in ms]
            if len(ms) == 2:
                row.append(f"{ms[1] / ms[0]:.1f}x")
        print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
