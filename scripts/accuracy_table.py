"""Accuracy table: each leave-one-out model on its own test split, beside cv and linear.

    python scripts/accuracy_table.py [--variant i3] [--rerun]   # markdown out, JSON in docs/

The model rows are the ``metrics.test`` that ``ssp export`` measured into each manifest with
the code of ``ssp eval --method model --model model_store/ssp-<v>-<split> --splits <split>``;
``--rerun`` evaluates them again instead.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ssp.ethucy import SPLITS
from ssp.evaluation import average, evaluate, make_method

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="i3")
    ap.add_argument("--rerun", action="store_true", help="re-evaluate the models")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    rows: dict[str, dict[str, dict]] = {"cv": {}, "linear": {}, args.variant: {}}
    for split in SPLITS:
        for name in ("cv", "linear"):
            rows[name][split] = evaluate(make_method(name), [split])[split]
        model = ROOT / "model_store" / f"ssp-{args.variant}-{split}"
        manifest = json.loads((model / "manifest.json").read_text())
        if args.rerun or "test" not in manifest.get("metrics", {}):
            rows[args.variant][split] = evaluate(make_method("model", model), [split])[split]
        else:
            rows[args.variant][split] = manifest["metrics"]["test"]
    for r in rows.values():
        r["average"] = average(r)
    (ROOT / "docs" / "accuracy.json").write_text(json.dumps(rows, indent=1))
    cols = [*SPLITS, "average"]
    print("ADE / FDE in metres (normalised: / 25.6), each model on its own leave-one-out test "
          "split; `fallback` = share of agents answered by constant velocity because the "
          "decoder lost them.\n")
    print("| method | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, r in rows.items():
        label = f"SSP {name.upper()}" if name == args.variant else name
        cells = [f"{r[c]['ade']:.3f} / {r[c]['fde']:.3f}" for c in cols]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("| (normalised) SSP | " + " | ".join(
        f"{rows[args.variant][c]['ade_norm']:.4f} / {rows[args.variant][c]['fde_norm']:.4f}"
        for c in cols) + " |")
    print("| SSP fallback share | " + " | ".join(
        f"{rows[args.variant][c].get('fallback', 0.0):.2f}" for c in cols) + " |")


if __name__ == "__main__":
    main()
