"""Why the service runs all torch work on one thread: the forward pass timed in a worker thread,
alone and while a second thread that has used torch is still alive (idle).

    python bench/bench_threads.py [--model model_store/ssp-all] [--repeats 20]

torch runs its CPU kernels on an OpenMP thread team per calling thread. With two teams alive on
this 2-core machine, libgomp stops spin-waiting between parallel regions and every region pays a
wake-up. Three cases, each in a fresh thread (the main thread never runs a kernel): ``alone``;
``beside an idle torch thread`` (another thread ran the forward once and now waits, as the
service's model loader did after warm-up); ``after that thread exited``. Prints the median ms of
each. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from common import median_ms

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "loadtest"))
from payloads import build_agents  # noqa: E402

from ssp.contracts.predictor import WindowInput
from ssp.core.geometry import Window  # noqa: E402
from ssp.models.ssp.predictor import FieldPredictor


def in_thread(fn: Callable[[], float]) -> float:
    """``fn()`` in a new thread; returns its result."""
    out: list[float] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="model_store/ssp-all")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    pred = FieldPredictor.load(args.model)
    tracks = build_agents(21)
    c = np.nanmean(tracks[:, -1], 0)
    half = pred.spec.extent_m / 2
    inputs = pred.rasterise([WindowInput(Window(c[0] - half, c[1] - half, pred.spec), tracks)])

    def timed() -> float:
        return median_ms(lambda: pred.forward(*inputs), args.repeats, warmup=5)

    res = {"alone": in_thread(timed)}
    release = threading.Event()

    def idle() -> None:
        pred.forward(*inputs)
        release.wait()

    other = threading.Thread(target=idle)
    other.start()
    res["beside an idle torch thread"] = in_thread(timed)
    release.set()
    other.join()
    res["after that thread exited"] = in_thread(timed)
    print(f"{args.model}: SSP forward, batch 1, {torch.get_num_threads()} threads, median of "
          f"{args.repeats}\n\n| case | forward ms |\n|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v:.1f} |")


if __name__ == "__main__":
    main()
