"""Accuracy tables: every leave-one-out model in model_store/ on its own test split, beside cv,
linear and published deterministic results; the interaction subset; the calibration of the
covariances.

    .venv/bin/python scripts/accuracy_table.py [--rerun] > docs/accuracy_tables.md
    # JSON in docs/accuracy.json

The model rows are the ``metrics.test`` that ``ssp export`` measured into each manifest with
the code of ``ssp eval --method model --model model_store/<name> --splits <split>``; ``--rerun``
(or a manifest measured before the interaction subset existed) evaluates them again. The
"constant velocity + calibrated covariance" row scores constant velocity with the fallback
covariance fitted on the split's val files (the ``cv`` block of ``ssp-<split>``'s manifest).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ssp.commands.eval import make_method
from ssp.core.baselines import constant_velocity
from ssp.core.calibration import cv_covariance, report
from ssp.data.ethucy import SPLITS
from ssp.data.windows import windows_for_split
from ssp.evaluation.benchmark import average, evaluate

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ablation_table  # noqa: E402  (scripts/ablation_table.py)
import calibration_families  # noqa: E402  (scripts/calibration_families.py)
import calibration_tails  # noqa: E402  (scripts/calibration_tails.py)
import lodo_table  # noqa: E402  (scripts/lodo_table.py)
import modes_table  # noqa: E402  (scripts/modes_table.py)

ROOT = Path(__file__).resolve().parent.parent
MODELS = (("agent", "SSP agent read-out (I3)", "ssp-{}"),
          ("ed", "SSP ED+F, field read-out", "ssp-ed-{}"),
          ("i3", "SSP I3, field read-out", "ssp-i3-{}"),
          ("i4", "SSP I4, field read-out", "ssp-i4-{}"),
          ("slstm", "Social-LSTM", "slstm-{}"))
# Published deterministic (single-answer) results on the same leave-one-out protocol, average
# ADE / FDE in metres, as quoted in the project's accuracy issue (#11).
PUBLISHED = (("EqMotion (Xu et al., CVPR 2023)", 0.49, 1.03),
             ("Trajectron++ deterministic (Salzmann et al., ECCV 2020)", 0.53, 1.11),
             ("Transformer TF (Giuliari et al., ICPR 2020)", 0.54, 1.17),
             ("MemoNet (Xu et al., CVPR 2022)", 0.55, 1.15))
NEEDED = ("ade_interact", "fde_interact")
CAL_KEYS = ("cover50", "cover90", "nll", "confidence", "within_radius")


def model_rows(rerun: bool) -> tuple[dict[str, dict], dict[str, str], dict[str, dict]]:
    rows: dict[str, dict[str, dict]] = {}
    labels: dict[str, str] = {}
    info: dict[str, dict[str, dict[str, Any]]] = {}
    for split in SPLITS:
        for name in ("cv", "linear"):
            rows.setdefault(name, {})[split] = evaluate(make_method(name), [split])[split]
        labels.update(cv="constant velocity", linear="linear")
        for key, label, pattern in MODELS:
            model = ROOT / "model_store" / pattern.format(split)
            if not (model / "manifest.json").is_file():
                continue
            manifest = json.loads((model / "manifest.json").read_text())
            test = manifest.get("metrics", {}).get("test", {})
            if rerun or not all(k in test for k in NEEDED):
                test = evaluate(make_method("model", model), [split])[split]
            labels[key] = label
            rows.setdefault(key, {})[split] = test
            info.setdefault(key, {})[split] = {"model": model.name,
                                               "epoch": manifest["training"].get("epoch")}
    return rows, labels, info


def cv_calibration() -> dict[str, dict[str, float]]:
    """Constant velocity with the calibrated fallback covariance of each split's model."""
    out = {}
    for split in SPLITS:
        mf = ROOT / "model_store" / f"ssp-{split}" / "manifest.json"
        if not mf.is_file():
            continue
        block = json.loads(mf.read_text())["calibration"]["cv"]
        ws = windows_for_split(split, "test", protocol=True)
        obs = np.concatenate([w.obs[w.eval_mask] for w in ws])
        gt = np.concatenate([w.fut[w.eval_mask] for w in ws])
        rep = report(gt - constant_velocity(obs), cv_covariance(obs, block, 12))
        out[split] = {**rep, "agents": len(obs)}
    return out


def pooled(per_split: dict[str, dict[str, float]]) -> dict[str, float]:
    """Agent-weighted means (every agent has 12 points, so coverage means pool exactly)."""
    w = np.array([per_split[s]["agents"] for s in SPLITS if s in per_split], float)
    return {k: float(np.dot(w, [per_split[s][k] for s in SPLITS if s in per_split]) / w.sum())
            for k in CAL_KEYS}


def _cells(r: dict[str, dict], a: str, b: str, cols: list[str], digits: int = 3) -> str:
    return " | ".join(f"{r[c][a]:.{digits}f} / {r[c][b]:.{digits}f}" for c in cols)


def print_tables(rows: dict, labels: dict, info: dict, cvcal: dict) -> None:
    cols = [*SPLITS, "average"]
    print("# Accuracy on the ETH/UCY leave-one-out protocol\n")
    print("Generated by `python scripts/accuracy_table.py > docs/accuracy.md` (numbers in "
          "docs/accuracy.json). 8 observed steps, 12 predicted (0.4 s each), every agent "
          "present in all 20 frames of a window scored; ADE / FDE in metres, each model on "
          "its own leave-one-out test split (`ssp eval --method model --model "
          "model_store/<name> --splits <split>` reproduces a cell). Training budgets: each "
          "model's manifest (`training`) and `logs/`.\n")
    print("| method | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, r in rows.items():
        print(f"| {labels[name]} | {_cells(r, 'ade', 'fde', cols)} |")
    for name in ("cv", "agent"):
        if name in rows:
            print(f"| {labels[name]} (normalised, the paper's unit: m / 25.6) | "
                  f"{_cells(rows[name], 'ade_norm', 'fde_norm', cols, 4)} |")
    for label, ade, fde in PUBLISHED:
        print(f"| {label} | " + " | " * (len(cols) - 1) + f"{ade:.2f} / {fde:.2f} |")
    print("\nThe interaction subset: agents with another agent within 1.5 m at the last observed "
          "step (share of the split's agents in the last row).\n")
    print("| method | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, r in rows.items():
        print(f"| {labels[name]} | {_cells(r, 'ade_interact', 'fde_interact', cols)} |")
    r = rows["cv"]
    print("| share of agents | " + " | ".join(f"{r[c]['interact']:.2f}" for c in cols) + " |")
    print("\n| model | " + " | ".join(SPLITS) + " |")
    print("|---|" + "---|" * len(SPLITS))
    for name in rows:
        if name in info:
            print(f"| {labels[name]}: epoch kept (0 = untrained) | " + " | ".join(
                str(info[name][s]["epoch"]) for s in SPLITS) + " |")
    if "agent" not in rows:
        return
    cal = {s: rows["agent"][s] for s in SPLITS}
    print("\n<a id=\"uncertainty\"></a>Calibration on the test splits: share of ground-truth "
          "points inside the 50 % and 90 % ellipses (nominal 0.50 / 0.90), mean negative "
          "log-likelihood (nats per point), mean `confidence` (predicted probability of being "
          "within 0.5 m) beside the observed share within 0.5 m.\n")
    print("| predictor | split | inside 50 % | inside 90 % | NLL | confidence | within 0.5 m |")
    print("|---|---|---|---|---|---|---|")
    for label, per in (("SSP agent read-out", cal), ("constant velocity + calibrated "
                                                     "covariance", cvcal)):
        for s, m in [*per.items(), ("pooled", pooled(per))]:
            print(f"| {label} | {s} | {m['cover50']:.3f} | {m['cover90']:.3f} | "
                  f"{m['nll']:.2f} | {m['confidence']:.3f} | {m['within_radius']:.3f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rerun", action="store_true", help="re-evaluate the models")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows, labels, info = model_rows(args.rerun)
    rows = {k: r for k, r in rows.items() if len(r) == len(SPLITS)}
    for r in rows.values():
        r["average"] = average(r)
    cvcal = cv_calibration()
    (ROOT / "docs" / "accuracy.json").write_text(json.dumps(
        {"models": {k: {s: {**m, **info.get(k, {}).get(s, {})} for s, m in r.items()}
                    for k, r in rows.items()},
         "cv_calibration": cvcal, "published": PUBLISHED}, indent=1))
    print_tables(rows, labels, info, cvcal)
    if calibration_tails.OUT.is_file():
        tails = json.loads(calibration_tails.OUT.read_text())["splits"]
        print("\nWhy the 50 % ellipse over-covers: the ratio q90 / q50 of the squared Mahalanobis "
              "distances of the truth under the network's own covariances and under the served "
              "ones (the blend; median over the 12 steps; a Gaussian has 3.32 whatever its "
              "covariance, and a per-step factor does not change the ratio; `python "
              "scripts/calibration_tails.py`, docs/calibration_tails.json). Standing: last "
              "observed displacement <= 0.05 m.\n")
        print(calibration_tails.markdown(tails))
    if calibration_families.OUT.is_file():
        fams = json.loads(calibration_families.OUT.read_text())
        worst = ", ".join(f"{f} {r['worst']:.3f} (pooled NLL {r['pooled']['nll']:.2f})"
                          for f, r in fams.items())
        print("\nRicher calibrations, each fitted on the split's val files and scored on its test "
              "files (the modelled agents; inside 50 % / inside 90 % / NLL; `python "
              "scripts/calibration_families.py`, docs/calibration_families.json): a factor per "
              "step and speed group chosen to balance the two misses, or a base covariance "
              f"that grows with speed. The largest miss of either ellipse: {worst}.\n")
        print(calibration_families.markdown(fams))
    if ablation_table.JSON.is_file():
        print("\n" + ablation_table.markdown(json.loads(ablation_table.JSON.read_text()),
                                             rows["cv"]))
    if modes_table.JSON.is_file():
        print_modes(json.loads(modes_table.JSON.read_text()))
    if lodo_table.JSON.is_file():
        print(f"\n{lodo_table.SECTION}\n\n{lodo_table.BEGIN}\n"
              f"{lodo_table.render(json.loads(lodo_table.JSON.read_text()))}\n{lodo_table.END}")


MODES_DESIGN = """
## <a id="modes"></a>Modes: K weighted futures per agent (issue 30)

Numbers from `python scripts/modes_table.py` (docs/modes.json, docs/modes_reliability.png),
which reads each manifest's `modes.metrics`: `ssp export` measured them on the split's test files
(the val files for `ssp-all`) with the code of `ssp eval --method model --model
model_store/ssp-<split> --modes`, which measures them again and prints the largest difference.
Protocol: every agent present in all 20 frames; best of K = the minimum over one agent's K most
probable modes, averaged over agents. Published rows are best of 20 as their papers report them.

**Design.** The same single pass: the mode head is one linear layer on the read-out MLP's last
hidden layer (128 -> 20 x (1 logit + 8 coefficients + 2 log-scales)), so the dense trunk and the
read-out run once and unchanged (`ssp/models/ssp/modes.py`). A component's mean is the read-out's
own mean plus a combination of 8 learned basis trajectories (heading frame); its Gaussian is
axis-aligned in the heading frame, `log sigma(t) = base(t) + u` along and across. Training
(`ssp train --readout modes --base model_store/ssp-<split>`, `scripts/train_modes.sh`,
`ssp/models/ssp/train_modes.py`): trunk and read-out frozen, so their outputs are computed once
(every train window once, as it is: `--aug-passes 1`; head training budgets of 5 minutes for
eth, hotel, univ, zara1 and 3 for zara2 and all, one thread, the commands in each manifest's
`modes.training`; the val minADE20 is flat after a few epochs, `logs/modes/history.json`); the
basis starts as the first principal directions of the train offsets and the components as their
k-means++ centres; the loss is winner-takes-all on the components' ADE (relaxed, 5 % to the
others) + 0.1 x the mixture negative log-likelihood with the means detached (it trains the
variances and the logits) + the cross entropy of the logits to the winner; model selection on
val minADE20. Calibration on the split's val files at export: a temperature of the logits per K
(the lowest top-mode ECE of the K most probable modes; eth's and hotel's first export had one for
all K and were exported again) and a variance factor per step (the HDR coverage of all 20
closest to 0.1 .. 0.9 on average); the top-level `positions` stay the read-out's (its rows
below are the single best estimate's ADE / FDE, identical to the table above). `ssp eval
--modes` reproduces a manifest's numbers to float32 rounding (ssp-eth: largest difference
2.2e-7 on 2026-12-23).
"""


def print_modes(data: dict) -> None:
    """The modes section (scripts/modes_table.py)."""
    print(MODES_DESIGN)
    print(modes_table.markdown(data))
    print("\n![Top-mode reliability and HDR coverage, test splits](modes_reliability.png)")


if __name__ == "__main__":
    main()
