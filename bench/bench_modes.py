"""What asking for modes costs (issue 30's target: at most +2 ms at K = 6 and +5 ms at K = 20 for
1024 agents, one thread; not asking: nothing).

    .venv/bin/python bench/bench_modes.py [--model model_store/ssp-all] [--threads 1]
        [--repeats 30] [--out docs/modes_cost.json]

One window of 1024 walkers (the read-out's benchmark crowd) through the model's predictor
(:class:`ssp.models.ssp.modes_predictor.ModesPredictor`: rasterise, forward, decode, as the
service's batch worker calls them) without modes and with K = 6 and 20, the calls interleaved
so that drift of the machine falls on all of them alike; the TorchScript forward alone
(``forward`` against ``forward_modes``); and the JSON of the answer's agents
(:func:`app.answer_json.agents_json`, with :func:`app.modes.modes_json` for the modes). Without
``--model`` a fresh untrained :class:`ssp.models.ssp.modes.ModesNet` of the shipped sizes (the
cost does not depend on the weights). Prints JSON lines and a markdown table; ``--out`` writes
them with the machine and the time. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from app.answer_json import agents_json
from app.modes import modes_json
from ssp.contracts.predictor import WindowInput, load_torchscript
from ssp.core.geometry import Window
from ssp.models.ssp.modes import ModesConfig, ModesNet
from ssp.models.ssp.modes_predictor import ModesPredictor
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig

KS = (0, 6, 20)
AGENTS = 1024


def _predictor(model: str | None) -> ModesPredictor:
    if model:
        return ModesPredictor(*load_torchscript(model))
    from ssp.core.geometry import RasterSpec

    net = ModesNet(NetConfig(variant="i3"), ReadoutConfig(), ModesConfig()).eval()
    manifest = {"name": "untrained modes i3", "version": "0", "kind": "ssp", "readout": "agent",
                "variant": "i3", "raster": RasterSpec().to_dict(),
                "calibration": {"model_scales": [1.0] * 12, "cv": {
                    "along": [0.01] * 12, "across": [0.01] * 12, "still": [0.01] * 12,
                    "scales": [1.0] * 12}},
                "modes": {"components": 20}}
    return ModesPredictor(torch.jit.script(net), manifest)


def _crowd(seed: int = 0) -> np.ndarray:
    """``[AGENTS, 8, 2]`` metres: walkers at 0.5-1.5 m/s inside a 25.6 m window."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(3.0, 22.6, (AGENTS, 2))
    ang = rng.uniform(0, 2 * np.pi, AGENTS)
    vel = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(0.2, 0.6, (AGENTS, 1))
    return start[:, None] + vel[:, None] * np.arange(-7, 1)[None, :, None]


def interleaved_ms(fns: dict[str, object], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median ms of each callable, the calls interleaved (one of each per round)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()  # type: ignore[operator]
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()  # type: ignore[operator]
            ts[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in ts.items()}


def measure(pred: ModesPredictor, repeats: int) -> list[dict[str, object]]:
    tracks = _crowd()
    win = Window(0.0, 0.0, pred.spec)
    rows: list[dict[str, object]] = []
    predict = {f"K={k}": (lambda k=k: pred.predict([WindowInput(win, tracks, modes=k)]))
               for k in KS}
    for key, ms in interleaved_ms(predict, repeats).items():
        rows.append({"part": "predictor (rasterise + forward + decode)", "modes": key, "ms": ms})
    occ, sem, tr = pred.rasterise([WindowInput(win, tracks)])
    mod, temp, sc = pred.module, pred.temperature, pred.scales
    with torch.inference_mode():
        fwd = {"K=0": lambda: mod(occ, sem, tr)}
        fwd.update({f"K={k}": (lambda k=k: mod.forward_modes(occ, sem, tr, k, temp, sc))
                    for k in KS[1:]})
        for key, ms in interleaved_ms(fwd, repeats).items():
            rows.append({"part": "TorchScript forward", "modes": key, "ms": ms})
    outs = {k: pred.predict([WindowInput(win, tracks, modes=k)]).windows[0] for k in KS}
    ids = [str(i) for i in range(AGENTS)]
    reasons: list[str | None] = [None] * AGENTS

    def js(k: int) -> bytes:
        o = outs[k]
        pos = np.round(o.positions_m, 4)
        cov = o.covariance_m2.astype(np.float32)
        m = None
        if o.modes is not None:
            from ssp.contracts.predictor import ModeSet

            ms_ = ModeSet(np.round(o.modes.probability, 6), np.round(o.modes.positions_m, 4),
                          o.modes.covariance_m2.astype(np.float32))
            m = modes_json(ms_)
        return agents_json(ids, pos, np.round(o.confidence, 4), cov, reasons, None, m)

    for key, ms in interleaved_ms({f"K={k}": (lambda k=k: js(k)) for k in KS},
                                  max(5, repeats // 3)).items():
        rows.append({"part": "JSON of the agents", "modes": key, "ms": ms,
                     "bytes": len(js(int(key[2:])))})
    return rows


def markdown(rows: list[dict[str, object]], title: str) -> str:
    """The rows as a markdown table, each with its difference to the same part without
    modes."""
    lines = [title, "", "| part | modes | ms | + ms over no modes |", "|---|---|---|---|"]
    base = {r["part"]: float(r["ms"]) for r in rows if r["modes"] == "K=0"}  # type: ignore
    for r in rows:
        ms = float(r["ms"])  # type: ignore[arg-type]
        lines.append(f"| {r['part']} | {r['modes']} | {ms:.2f} | {ms - base[r['part']]:+.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="a model directory with modes")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--update-docs", default=None, metavar="FILE",
                    help="write the table between FILE's <!-- modes-cost --> markers")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pred = _predictor(args.model)
    rows = measure(pred, args.repeats)
    machine = (f"{platform.processor() or platform.machine()}, {args.threads} thread(s), "
               f"torch {torch.__version__}")
    for r in rows:
        print(json.dumps({"model": pred.name, "agents": AGENTS, **r}))
    utc = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M")
    table = markdown(rows, f"{pred.name}, {AGENTS} agents in one window, {machine}, {utc} UTC")
    print("\n" + table)
    if args.update_docs:
        doc = Path(args.update_docs)
        head, rest = doc.read_text().split("<!-- modes-cost -->", 1)
        _, tail = rest.split("<!-- /modes-cost -->", 1)
        doc.write_text(f"{head}<!-- modes-cost -->\n{table}\n<!-- /modes-cost -->{tail}")
    if args.out:
        Path(args.out).write_text(json.dumps({
            "command": "python bench/bench_modes.py " + " ".join(sys.argv[1:]),
            "model": pred.name, "agents": AGENTS, "machine": machine,
            "cpu": platform.processor() or platform.machine(),
            "utc": utc, "rows": rows},
            indent=1) + "\n")


if __name__ == "__main__":
    main()
