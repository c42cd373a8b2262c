"""The leave-one-dataset-out (LODO) table and the OpenTraj datasets section of docs/accuracy.md.

    PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py            # measure, then write
    PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py --from-json # rewrite from the JSON

For every converted OpenTraj dataset (:mod:`ssp.data.opentraj`), on the protocol windows of its
*test* part tiled as the service tiles a request without a ``scene_id``: constant velocity, the
previous production model (``ssp-all`` of ``BASELINE_COMMIT``, trained on ETH/UCY only), the
LODO model ``runs/lodo-<dataset>/best.pt`` (trained on ETH/UCY and the other OpenTraj datasets,
selected on their val parts; run eagerly, :class:`EagerMethod`) and the shipped
``model_store/ssp-all`` (trained on all of them, so not held out). The exported models run as
the service runs them (:class:`ssp.evaluation.benchmark.ModelMethod`). Scores are cached in
``runs/lodo-cache.json`` by the weights' hash. The numbers go to ``docs/lodo.json``; each LODO
run's training record (no weights), history and log to ``docs/lodo/lodo-<dataset>/``; the
tables to docs/accuracy.md between ``BEGIN`` and ``END``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.core.geometry import DEFAULT_SPEC
from ssp.data import opentraj
from ssp.data.ethucy import data_dir
from ssp.data.windows import load_windows, opentraj_windows
from ssp.evaluation.benchmark import ModelMethod, cv_method, evaluate_windows
from ssp.models.ssp.network import NetConfig
from ssp.models.ssp.readout import ReadoutConfig, ReadoutNet
from ssp.models.ssp.train_readout import predict_windows
from ssp.registry import load_predictor
from ssp.training.loop import subsample

ROOT = Path(__file__).resolve().parents[1]
#: The commit whose model_store/ssp-all is "today's" model (ETH/UCY only).
BASELINE_COMMIT = "440a3e8"
BEGIN, END = "<!-- lodo-table -->", "<!-- /lodo-table -->"
SECTION = "## <a id=\"lodo\"></a>Scenes outside ETH/UCY: leave one dataset out (issue 28)"
JSON = ROOT / "docs" / "lodo.json"
KEYS = ("ade", "fde", "windows", "agents")
#: Issue 28: a LODO model's ADE at least this share below constant velocity's.
TARGET_BELOW_CV = 0.10
log = logging.getLogger("lodo_table")


def baseline_dir(runs: Path) -> Path:
    """``ssp-all`` as of :data:`BASELINE_COMMIT`, written out of git into ``runs/``."""
    out = runs / f"baseline-ssp-all-{BASELINE_COMMIT}"
    if not (out / "model.pt").exists():
        out.mkdir(parents=True, exist_ok=True)
        for name in ("manifest.json", "model.pt"):
            blob = subprocess.run(["git", "-C", str(ROOT), "show",
                                   f"{BASELINE_COMMIT}:model_store/ssp-all/{name}"],
                                  check=True, capture_output=True).stdout
            (out / name).write_bytes(blob)
    return out


class EagerMethod:
    """A LODO run's ``best.pt`` run eagerly (:func:`ssp.models.ssp.train_readout.predict_windows`:
    the same windows, agents and raster as the exported model; no export needed), constant
    velocity for the agents it does not predict."""

    def __init__(self, checkpoint: Path) -> None:
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        self.net = ReadoutNet(NetConfig.from_dict(ck["meta"]["net"]),
                              ReadoutConfig.from_dict(ck["meta"]["readout_cfg"]),
                              DEFAULT_SPEC.size)
        self.net.load_state_dict(ck["model"])
        self.net.eval()

    def __call__(self, windows: list) -> list[np.ndarray]:
        preds = cv_method(windows)
        for p, w, r in zip(preds, windows, predict_windows(self.net, windows, {}), strict=True):
            p[w.eval_mask] = r[0]
        return preds


def file_sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def score(model: Path | None, windows: list, cache: dict[str, Any], key: str
          ) -> dict[str, Any]:
    """ADE / FDE of constant velocity (``model`` None), an exported model directory (run as the
    service runs it) or a LODO run's ``best.pt``; cached under ``key`` + the weights' hash."""
    if model is None:
        method: Any = cv_method
        tag = "cv"
    elif model.is_dir():
        method, tag = ModelMethod(load_predictor(model)), file_sha(model / "model.pt")
    else:
        method, tag = EagerMethod(model), file_sha(model)
    full = f"{key}:{tag}:{opentraj.load_index().get('opentraj_commit')}"
    if full not in cache:
        res = evaluate_windows(method, windows)
        cache[full] = {k: res[k] for k in KEYS}
    return cache[full]


def keep_records(runs: Path, run_name: str, docs: Path) -> None:
    """A run's training record (meta of ``best.pt``, no weights), history and log into
    ``docs/lodo/<run_name>`` (``lodo-<dataset>``, or ``world`` for the world candidate)."""
    run = runs / run_name
    out = docs / "lodo" / run_name
    out.mkdir(parents=True, exist_ok=True)
    ck = torch.load(run / "best.pt", map_location="cpu", weights_only=False)
    record = {"name": run_name, "epoch": ck.get("epoch"), "val": ck.get("val"),
              "best_sha256": file_sha(run / "best.pt"), "meta": ck["meta"]}
    (out / "training.json").write_text(json.dumps(record, indent=1) + "\n")
    for src in (run / "history.json", run / "train.log"):
        if src.exists():
            shutil.copyfile(src, out / src.name)


def world_record(best: Path) -> dict[str, Any]:
    """The world run's kept epoch, its val numbers per source and its command line."""
    ck = torch.load(best, map_location="cpu", weights_only=False)
    return {"epoch": ck.get("epoch"), "val": ck.get("val"),
            "command": ck["meta"].get("command"), "best_sha256": file_sha(best)}


def measure(runs: Path, docs: Path, n_windows: int, world_run: str = "world"
            ) -> dict[str, Any]:
    base = baseline_dir(runs)
    new = ROOT / "model_store" / "ssp-all"
    cache_path = runs / "lodo-cache.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    mn = json.loads((new / "manifest.json").read_text())
    # a world run that is not (yet) the shipped ssp-all is scored as a candidate beside it
    world, shipped_world = runs / world_run / "best.pt", mn.get("split") == "world"
    rows: dict[str, Any] = {}
    for name in opentraj.DATASETS:
        ws = subsample(opentraj_windows(name, "test", protocol=True), n_windows)
        key = f"{name}/{n_windows}"
        row = {"cv": score(None, ws, cache, key), "baseline": score(base, ws, cache, key)}
        best = runs / f"lodo-{name}" / "best.pt"
        if best.exists():
            row["lodo"] = score(best, ws, cache, key)
            keep_records(runs, f"lodo-{name}", docs)
        row["ssp_all"] = score(new, ws, cache, key)
        if world.exists() and not shipped_world:
            row["world"] = score(world, ws, cache, key)
        rows[name] = row
        cache_path.write_text(json.dumps(cache, indent=1))
        log.info("%s: %s", name, json.dumps(row))
    mb = json.loads((base / "manifest.json").read_text())
    ethucy_val = {"baseline": mb["metrics"]["val_files"], "ssp_all": mn["metrics"]["val_files"]}
    if "world" in next(iter(rows.values())):
        val = load_windows("all", "val", data_dir(), protocol=True)
        ethucy_val["world"] = score(world, val, cache, "ethucy-val")
        cache_path.write_text(json.dumps(cache, indent=1))
        ethucy_val["world_training"] = {"run": world_run, **world_record(world)}
        keep_records(runs, world_run, docs)
    return {"baseline_commit": BASELINE_COMMIT, "datasets": rows, "test_windows": n_windows,
            "ethucy_val": ethucy_val,
            "ssp_all_training": {k: mn["training"].get(k) for k in ("command", "epoch", "val")},
            "ssp_all_split": mn.get("split"),
            "ssp_all_modes": mn.get("modes", {}).get("val")}


def pct(a: float, b: float) -> str:
    return f"{100.0 * (a - b) / b:+.1f} %"


def lodo_table(data: dict[str, Any]) -> list[str]:
    """The LODO table; the shipped ``ssp-all`` gets a column of its own once it is not the
    previous model, a world candidate that is not shipped gets one too."""
    world = any("world" in r for r in data["datasets"].values())
    shipped = data.get("ssp_all_split") == "world"
    head = ("| held-out dataset | windows | agents | CV ADE / FDE | previous ssp-all (ETH/UCY) "
            "ADE / FDE | LODO model ADE / FDE | LODO vs CV (ADE) | LODO vs previous ssp-all |")
    rule = "|---|---:|---:|---:|---:|---:|---:|---:|"
    if shipped:
        head += " shipped ssp-all (not held out) ADE / FDE |"
        rule += "---:|"
    if world:
        head += " world model (not held out) ADE / FDE | world vs CV (ADE) |"
        rule += "---:|---:|"
    out = [head, rule]
    for name, r in data["datasets"].items():
        cv, b, s = r["cv"], r["baseline"], r["ssp_all"]
        lo = r.get("lodo")
        lcell = f"{lo['ade']:.3f} / {lo['fde']:.3f}" if lo else "not trained"
        line = (f"| {name} | {cv['windows']} | {cv['agents']} | {cv['ade']:.3f} / "
                f"{cv['fde']:.3f} | {b['ade']:.3f} / {b['fde']:.3f} | {lcell} | "
                f"{pct(lo['ade'], cv['ade']) if lo else '-'} | "
                f"{pct(lo['ade'], b['ade']) if lo else '-'} |")
        if shipped:
            line += f" {s['ade']:.3f} / {s['fde']:.3f} |"
        if world:
            w = r["world"]
            line += f" {w['ade']:.3f} / {w['fde']:.3f} | {pct(w['ade'], cv['ade'])} |"
        out.append(line)
    return out


def target_text(data: dict[str, Any]) -> str:
    """Where issue 28's target stands: every held-out dataset at least 10 % below CV."""
    gains = {n: 1.0 - r["lodo"]["ade"] / r["cv"]["ade"] for n, r in data["datasets"].items()
             if "lodo" in r}
    met = [n for n, g in gains.items() if g >= TARGET_BELOW_CV]
    if not gains:
        return "No LODO model trained yet."
    return (f"Target: every held-out dataset's ADE at least {TARGET_BELOW_CV:.0%} below CV: "
            f"{'met' if len(met) == len(data['datasets']) else 'not met'} "
            f"({len(met)} of {len(data['datasets'])} datasets; LODO vs CV "
            f"{-max(gains.values()):+.1%} to {-min(gains.values()):+.1%} in ADE).")


def training_text(data: dict[str, Any]) -> str:
    """How the shipped ssp-all and the LODO models were trained (and the world candidate, when
    it is not the shipped model)."""
    lodo = ("Each LODO model is fine-tuned from the previous `ssp-all` (commit "
            f"{data['baseline_commit']}, ETH/UCY only, which never saw any OpenTraj data) on the "
            "ETH/UCY train files and the train parts of the other OpenTraj datasets, selected on "
            "the mean of the ETH/UCY and OpenTraj val parts' ADEs (`scripts/train_world.sh`).")
    if data.get("ssp_all_split") == "world":
        return (f"The shipped `ssp-all` is trained (split `world`) the same way on all of them. "
                f"{lodo}")
    ev = data["ethucy_val"]
    text = (f"The shipped `ssp-all` is still the ETH/UCY-only model (split "
            f"`{data.get('ssp_all_split')}`). {lodo}")
    if "world" in ev:
        wt = ev["world_training"]
        text += (f" The world model (`runs/{wt.get('run', 'world')}`, split `world`: the same "
                 f"fine-tune on all of them, epoch {wt.get('epoch')} kept) is not shipped: "
                 f"on the ETH/UCY val files it scores {ev['world']['ade']:.3f} m ADE against the "
                 f"shipped model's {ev['ssp_all']['ade']:.3f}, and issue 28 asks for no worse.")
    return text


def datasets_table(index: dict[str, Any]) -> list[str]:
    out = ["| dataset | conversion to metres and 0.4 s | kept | train / val / test files | "
           "rows | walking speed (median, m/s) | size | licence |",
           "|---|---|---|---|---:|---:|---:|---|"]
    for name, d in index["datasets"].items():
        st = d["stats"]
        files = " / ".join(str(len(d["parts"][p])) for p in ("train", "val", "test"))
        out.append(f"| {name} ({d['title']}) | {d['conversion']} | {d['kept']} | {files} | "
                   f"{st['rows']} | {st['speed']['median_m_s']:.2f} | "
                   f"{st['bytes'] / 1e3:.0f} kB | {d['licence']} |")
    return out


def render(data: dict[str, Any], index: dict[str, Any] | None = None) -> str:
    index = index or opentraj.load_index()
    ev = data["ethucy_val"]
    b, n = ev["baseline"], ev["ssp_all"]
    shipped_world = data.get("ssp_all_split") == "world"
    lines = [
        "Generated by `PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py` (numbers in "
        "`docs/lodo.json`). Metres; protocol windows (agents present in all 20 steps) of each "
        "dataset's test part (a fixed random subset of "
        f"{data.get('test_windows') or 'all'} windows where there are more), tiled the way the "
        "service tiles a request without a `scene_id` (no scene map); the exported models run "
        "as the service runs them, the LODO models (`runs/lodo-<dataset>/best.pt`, records in "
        "`docs/lodo/`) eagerly on the same windows.", "",
        training_text(data), "",
        *lodo_table(data), "", target_text(data), "",
        "ETH/UCY val files (the production model's selection files, 690 protocol windows):", "",
        "| model | ADE | FDE |", "|---|---:|---:|",
        f"| previous ssp-all (ETH/UCY only) | {b['ade']:.3f} | {b['fde']:.3f} |",
        *([f"| shipped ssp-all (ETH/UCY + OpenTraj) | {n['ade']:.3f} | {n['fde']:.3f} |"]
          if shipped_world else []),
        *([f"| world model (ETH/UCY + OpenTraj, not shipped) | {ev['world']['ade']:.3f} | "
           f"{ev['world']['fde']:.3f} |"] if "world" in ev and not shipped_world else []), "",
        "### The OpenTraj datasets", "",
        "Converted by `scripts/convert_opentraj.py` from crowdbotp/OpenTraj (commit "
        f"`{index.get('opentraj_commit', '?')[:10]}`) into `data/opentraj/<dataset>/` "
        "(ETH/UCY format: frame, agent, x, y; metres; frame step 10 = 0.4 s); "
        "`data/opentraj/index.json` lists the parts. Tracks are split at gaps, linearly "
        "interpolated onto the 0.4 s grid and cut at part boundaries (20 steps dropped "
        "between parts split by time), so no track crosses parts. Walking speed: per track of "
        f"at least 8 steps its median step speed, median over the tracks at or above "
        f"{opentraj.STANDING_M_S} m/s (tests/test_opentraj.py recomputes it from the files). "
        "Town Centre is not included: its ground truth file is not in the OpenTraj clone "
        "available here.", "",
        *datasets_table(index), "",
        " ".join(f"![{k}](opentraj/{k}.png)" for k in index["datasets"]),
    ]
    return "\n".join(lines)


def write_block(doc: Path, block: str) -> None:
    text = doc.read_text()
    if BEGIN not in text:
        text = text.rstrip("\n") + f"\n\n{SECTION}\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    doc.write_text(f"{head}{BEGIN}\n{block}\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs")
    ap.add_argument("--world", default="world",
                    help="the run under --runs scored as the world candidate (runs/<world>)")
    ap.add_argument("--json", type=Path, default=JSON)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "accuracy.md")
    ap.add_argument("--from-json", action="store_true", help="only rewrite the doc block")
    ap.add_argument("--windows", type=int, default=200,
                    help="a fixed random subset of each test part's windows (0 = all)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.from_json:
        data = json.loads(args.json.read_text())
    else:
        data = measure(args.runs, args.doc.parent, args.windows, args.world)
        args.json.write_text(json.dumps(data, indent=1) + "\n")
    write_block(args.doc, render(data, opentraj.load_index()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
