"""Accuracy table: every leave-one-out model in model_store/ on its own test split, beside cv
and linear, and the per-split choice between the SSP variants made on val.

    python scripts/accuracy_table.py [--rerun] > docs/accuracy.md   # JSON in docs/accuracy.json

The model rows are the ``metrics.test`` that ``ssp export`` measured into each manifest with
the code of ``ssp eval --method model --model model_store/<name> --splits <split>``; ``--rerun``
evaluates them again instead. "SSP (best on val)" takes, per split, the variant whose exported
model scored the lowest ADE on the split's *val* files (the decoder-tuning table in its
manifest; the test files are never looked at for the choice).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from ssp.ethucy import SPLITS
from ssp.evaluation import average, evaluate, make_method

ROOT = Path(__file__).resolve().parent.parent
MODELS = (("ed", "SSP ED+F", "ssp-ed-{}"), ("i3", "SSP I3", "ssp-i3-{}"),
          ("i4", "SSP I4", "ssp-i4-{}"), ("slstm", "Social-LSTM", "slstm-{}"))
CHOICE = ("i3", "i4")


def val_ade(manifest: dict[str, Any]) -> float:
    tuning = manifest.get("decoder_tuning") or []
    if tuning:
        return min(r["ade"] for r in tuning)
    return float(manifest["training"]["val"]["ade"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rerun", action="store_true", help="re-evaluate the models")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    rows: dict[str, dict[str, dict]] = {"cv": {}, "linear": {}}
    labels = {"cv": "constant velocity", "linear": "linear"}
    val: dict[str, dict[str, float]] = {}
    info: dict[str, dict[str, dict[str, Any]]] = {}  # labels per model and split
    for split in SPLITS:
        for name in ("cv", "linear"):
            rows[name][split] = evaluate(make_method(name), [split])[split]
        for key, label, pattern in MODELS:
            model = ROOT / "model_store" / pattern.format(split)
            if not (model / "manifest.json").is_file():
                continue
            manifest = json.loads((model / "manifest.json").read_text())
            labels[key] = label
            if args.rerun or "test" not in manifest.get("metrics", {}):
                res = evaluate(make_method("model", model), [split])[split]
            else:
                res = manifest["metrics"]["test"]
            rows.setdefault(key, {})[split] = res
            info.setdefault(key, {})[split] = {"model": model.name,
                                               "epoch": manifest["training"].get("epoch")}
            val.setdefault(key, {})[split] = val_ade(manifest)
    have = [k for k in CHOICE if k in rows and len(rows[k]) == len(SPLITS)]
    if have:
        rows["best"] = {}
        labels["best"] = "SSP (best on val)"
        for split in SPLITS:
            k = min(have, key=lambda v: val[v][split])
            rows["best"][split] = rows[k][split]
            info.setdefault("best", {})[split] = {**info[k][split], "variant": k,
                                                  "val_ade": val[k][split]}
    complete = {k: r for k, r in rows.items() if len(r) == len(SPLITS)}
    for r in complete.values():
        r["average"] = average(r)
    (ROOT / "docs" / "accuracy.json").write_text(json.dumps(
        {k: {s: {**m, **info.get(k, {}).get(s, {})} for s, m in r.items()}
         for k, r in complete.items()}, indent=1))
    cols = [*SPLITS, "average"]
    print("ADE / FDE in metres, each model on its own leave-one-out test split "
          "(`ssp eval --method model --model model_store/<name> --splits <split>`); "
          "normalised = metres / 25.6 (the raster window); `fallback` = share of agents "
          "answered by constant velocity because the decoder lost them.\n")
    print("| method | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, r in complete.items():
        cells = [f"{r[c]['ade']:.3f} / {r[c]['fde']:.3f}" for c in cols]
        print(f"| {labels[name]} | " + " | ".join(cells) + " |")
    for name, r in complete.items():
        if name in ("cv", "linear", "slstm"):
            continue
        print(f"| {labels[name]} (normalised) | " + " | ".join(
            f"{r[c]['ade_norm']:.4f} / {r[c]['fde_norm']:.4f}" for c in cols) + " |")
    for name, r in complete.items():
        if name in ("cv", "linear"):
            continue
        print(f"| {labels[name]} fallback share | " + " | ".join(
            f"{r[c].get('fallback', 0.0):.2f}" for c in cols) + " |")
    for name in complete:
        if name in ("cv", "linear"):
            continue
        print(f"| {labels[name]} epoch kept (0 = untrained) | " + " | ".join(
            str(info[name][c]["epoch"]) for c in SPLITS) + " | |")
    if "best" in complete:
        print("\nVariant chosen on val per split (val ADE of each candidate, metres): " + "; ".join(
            f"{s}: **{info['best'][s]['variant'].upper()}** ("
            + ", ".join(f"{v.upper()} {val[v][s]:.3f}" for v in have) + ")" for s in SPLITS)
            + ".")


if __name__ == "__main__":
    main()
