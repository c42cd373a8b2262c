"""The leave-one-dataset-out (LODO) table and the OpenTraj datasets section of docs/accuracy.md.

    PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py            # measure, then write
    PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py --from-json # rewrite from the JSON

For every converted OpenTraj dataset (:mod:`ssp.data.opentraj`), on the protocol windows of its
*test* part tiled as the service tiles a request without a ``scene_id``: constant velocity, the
previous production model (``ssp-all`` of ``BASELINE_COMMIT``, trained on ETH/UCY only), the
LODO model ``runs/lodo-<dataset>`` (trained on ETH/UCY and the other OpenTraj datasets,
selected on their val parts; exported on the fly into ``runs/lodo-<dataset>/export``) and the
shipped ``model_store/ssp-all`` (trained on all of them, so not held out). Every model runs as
the service runs it (:class:`ssp.evaluation.benchmark.ModelMethod`). The numbers go to
``docs/lodo.json``; each LODO run's manifest (without weights), history and log to
``docs/lodo/lodo-<dataset>/``; the tables to docs/accuracy.md between ``BEGIN`` and ``END``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
from pathlib import Path
from typing import Any

from ssp.data import opentraj
from ssp.data.windows import opentraj_windows
from ssp.evaluation.benchmark import ModelMethod, cv_method, evaluate_windows
from ssp.models.ssp.export import export_readout
from ssp.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]
#: The commit whose model_store/ssp-all is "today's" model (ETH/UCY only).
BASELINE_COMMIT = "440a3e8"
BEGIN, END = "<!-- lodo-table -->", "<!-- /lodo-table -->"
SECTION = "## <a id=\"lodo\"></a>Scenes outside ETH/UCY: leave one dataset out (issue 28)"
JSON = ROOT / "docs" / "lodo.json"
KEYS = ("ade", "fde", "windows", "agents")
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


def lodo_dir(runs: Path, name: str) -> Path:
    """The exported LODO model of ``name`` (exported from ``best.pt`` when missing)."""
    run = runs / f"lodo-{name}"
    out = run / "export"
    if not (out / "model.pt").exists() or (out / "model.pt").stat().st_mtime < \
            (run / "best.pt").stat().st_mtime:
        export_readout(run / "best.pt", out, name=f"lodo-{name}", evaluate_metrics=False)
    return out


def score(model_dir: Path | None, windows: list) -> dict[str, Any]:
    method = cv_method if model_dir is None else ModelMethod(load_predictor(model_dir))
    res = evaluate_windows(method, windows)
    return {k: res[k] for k in KEYS}


def keep_records(runs: Path, name: str, docs: Path) -> None:
    """A LODO run's manifest (no weights), history and log into ``docs/lodo/lodo-<name>``."""
    run = runs / f"lodo-{name}"
    out = docs / "lodo" / f"lodo-{name}"
    out.mkdir(parents=True, exist_ok=True)
    for src, dst in ((run / "export" / "manifest.json", "manifest.json"),
                     (run / "history.json", "history.json"), (run / "train.log", "train.log")):
        if src.exists():
            shutil.copyfile(src, out / dst)


def measure(runs: Path, docs: Path) -> dict[str, Any]:
    base = baseline_dir(runs)
    new = ROOT / "model_store" / "ssp-all"
    rows: dict[str, Any] = {}
    for name in opentraj.DATASETS:
        ws = opentraj_windows(name, "test", protocol=True)
        row = {"cv": score(None, ws), "baseline": score(base, ws)}
        if (runs / f"lodo-{name}" / "best.pt").exists():
            row["lodo"] = score(lodo_dir(runs, name), ws)
            keep_records(runs, name, docs)
        row["ssp_all"] = score(new, ws)
        rows[name] = row
        log.info("%s: %s", name, json.dumps(row))
    mb = json.loads((base / "manifest.json").read_text())
    mn = json.loads((new / "manifest.json").read_text())
    return {"baseline_commit": BASELINE_COMMIT, "datasets": rows,
            "ethucy_val": {"baseline": mb["metrics"]["val_files"],
                           "ssp_all": mn["metrics"]["val_files"]},
            "ssp_all_training": {k: mn["training"].get(k) for k in ("command", "epoch", "val")},
            "ssp_all_split": mn.get("split"),
            "ssp_all_modes": mn.get("modes", {}).get("val")}


def pct(a: float, b: float) -> str:
    return f"{100.0 * (a - b) / b:+.1f} %"


def lodo_table(data: dict[str, Any]) -> list[str]:
    out = ["| held-out dataset | windows | agents | CV ADE / FDE | previous ssp-all (ETH/UCY) "
           "ADE / FDE | LODO model ADE / FDE | LODO vs CV (ADE) | LODO vs previous ssp-all | "
           "shipped ssp-all (not held out) ADE / FDE |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in data["datasets"].items():
        cv, b, s = r["cv"], r["baseline"], r["ssp_all"]
        lo = r.get("lodo")
        lcell = f"{lo['ade']:.3f} / {lo['fde']:.3f}" if lo else "not trained"
        out.append(f"| {name} | {cv['windows']} | {cv['agents']} | {cv['ade']:.3f} / "
                   f"{cv['fde']:.3f} | {b['ade']:.3f} / {b['fde']:.3f} | {lcell} | "
                   f"{pct(lo['ade'], cv['ade']) if lo else '-'} | "
                   f"{pct(lo['ade'], b['ade']) if lo else '-'} | "
                   f"{s['ade']:.3f} / {s['fde']:.3f} |")
    return out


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
    lines = [
        "Generated by `PYTHONPATH=$PWD .venv/bin/python scripts/lodo_table.py` (numbers in "
        "`docs/lodo.json`). Metres; protocol windows (agents present in all 20 steps) of each "
        "dataset's test part, tiled the way the service tiles a request without a `scene_id` "
        "(no scene map); every model run as the service runs it.", "",
        f"The shipped `ssp-all` is trained (split `{data.get('ssp_all_split')}`) on the ETH/UCY "
        "train files and the train parts of all the OpenTraj datasets below, fine-tuned from "
        f"the previous `ssp-all` (commit {data['baseline_commit']}, ETH/UCY only) and "
        "selected on the mean of the ETH/UCY and OpenTraj val parts' ADEs. Each LODO model "
        "is fine-tuned the same way without its held-out dataset (the previous `ssp-all` "
        "never saw any OpenTraj data).", "",
        *lodo_table(data), "",
        "ETH/UCY val files (the production model's selection files, 690 protocol windows):", "",
        "| model | ADE | FDE |", "|---|---:|---:|",
        f"| previous ssp-all (ETH/UCY only) | {b['ade']:.3f} | {b['fde']:.3f} |",
        f"| shipped ssp-all (ETH/UCY + OpenTraj) | {n['ade']:.3f} | {n['fde']:.3f} |", "",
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
    ap.add_argument("--json", type=Path, default=JSON)
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "accuracy.md")
    ap.add_argument("--from-json", action="store_true", help="only rewrite the doc block")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.from_json:
        data = json.loads(args.json.read_text())
    else:
        data = measure(args.runs, args.doc.parent)
        args.json.write_text(json.dumps(data, indent=1) + "\n")
    write_block(args.doc, render(data, opentraj.load_index()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
