"""The ablation table (issue "predictions worth calling", item 4), in the form of the paper's
Table I: each trunk variant with the agent read-out, and the agent-only head, on the five
leave-one-out test splits, whole set and interaction subset, at the one budget of
``scripts/ablation_readout.sh``.

    .venv/bin/python scripts/ablation_table.py --collect   # runs/abl-*/export -> docs/ablation.json
    .venv/bin/python scripts/ablation_table.py             # the Markdown, from docs/ablation.json

``--collect`` reads every exported ablation run (``runs/abl-<variant>-<split>[-agentonly]-s<seed>
/export/manifest.json``: the test metrics ``ssp export`` measured, the training record) into
``docs/ablation.json``, which is committed (``runs/`` is not): a run found there replaces its
entry (row, split, seed), and the entries of runs no longer on disk are kept (:func:`merge`).
A cell with two seeds shows their mean and, after ``±``, half their range; the average column
averages the per-split means.
``scripts/accuracy_table.py`` prints the same section into ``docs/accuracy.md``.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
JSON = ROOT / "docs" / "ablation.json"
SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
ROWS = (("ed", "ED (encoder-decoder, no interaction)"), ("i1", "I1"), ("i2", "I2"),
        ("i3", "I3 (shipped trunk)"), ("i4", "I4 (I3 + scene semantics)"),
        ("i3-agentonly", "agent only (no dense features: no neighbours, no scene)"))
RUN_RE = re.compile(r"^abl-(?P<v>ed|i\d)-(?P<split>[a-z0-9]+)(?P<ao>-agentonly)?-s(?P<seed>\d+)$")
KEYS = ("ade", "fde", "ade_interact", "fde_interact", "cover50", "cover90", "nll", "agents",
        "interact")


def collect(runs: Path = ROOT / "runs") -> dict[str, Any]:
    """Every exported ablation run's test metrics and training record."""
    out: dict[str, Any] = {}
    for mf in sorted(runs.glob("abl-*/export/manifest.json")):
        m = RUN_RE.match(mf.parent.parent.name)
        if not m:
            continue
        man = json.loads(mf.read_text())
        tr = man["training"]
        row = m["v"] + ("-agentonly" if m["ao"] else "")
        out.setdefault(row, {}).setdefault(m["split"], {})[m["seed"]] = {
            **{k: man["metrics"]["test"][k] for k in KEYS},
            "epoch": tr.get("epoch"), "val_ade": tr.get("val", {}).get("ade"),
            "budget": budget(tr["command"]), "command": tr["command"]}
    return out


def merge(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``old``'s entries (row -> split -> seed -> metrics) with those of ``new`` added or
    replaced; neither argument is changed."""
    out = {row: {split: dict(seeds) for split, seeds in splits.items()}
           for row, splits in old.items()}
    for row, splits in new.items():
        for split, seeds in splits.items():
            out.setdefault(row, {}).setdefault(split, {}).update(seeds)
    return out


def budget(command: str) -> dict[str, int]:
    """``epochs``, ``epoch_windows``, ``batch_size`` of an ``ssp train`` command line."""
    words = command.split()
    return {k.replace("-", "_"): int(words[words.index(f"--{k}") + 1])
            for k in ("epochs", "epoch-windows", "batch-size")}


def _cell(per_seed: dict[str, dict], a: str, b: str) -> tuple[str, float, float]:
    xs = [r[a] for r in per_seed.values()]
    ys = [r[b] for r in per_seed.values()]
    ma, mb = sum(xs) / len(xs), sum(ys) / len(ys)
    if len(xs) == 1:
        return f"{ma:.3f} / {mb:.3f}", ma, mb
    return (f"{ma:.3f}±{(max(xs) - min(xs)) / 2:.3f} / {mb:.3f}±{(max(ys) - min(ys)) / 2:.3f}",
            ma, mb)


def table(data: dict[str, Any], a: str, b: str, cv: dict[str, dict] | None) -> list[str]:
    lines = ["| trunk | " + " | ".join(SPLITS) + " | average | seeds |",
             "|---|" + "---|" * (len(SPLITS) + 2)]
    if cv:
        cells = [f"{cv[s][a]:.3f} / {cv[s][b]:.3f}" for s in SPLITS]
        avg = (sum(cv[s][a] for s in SPLITS) / 5, sum(cv[s][b] for s in SPLITS) / 5)
        lines.append("| constant velocity | " + " | ".join(cells)
                     + f" | {avg[0]:.3f} / {avg[1]:.3f} | - |")
    for key, label in ROWS:
        per_split = data.get(key, {})
        cells, sa, sb = [], [], []
        for s in SPLITS:
            if s not in per_split:
                cells.append("not run")
                continue
            text, ma, mb = _cell(per_split[s], a, b)
            cells.append(text)
            sa.append(ma)
            sb.append(mb)
        avg = (f"{sum(sa) / len(sa):.3f} / {sum(sb) / len(sb):.3f}"
               if len(sa) == len(SPLITS) else "-")
        seeds = sorted({k for r in per_split.values() for k in r}) or ["-"]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {avg} | {','.join(seeds)} |")
    return lines


def markdown(data: dict[str, Any], cv: dict[str, dict] | None = None) -> str:
    """The ablation section of docs/accuracy.md."""
    any_run = next((r for per in data.values() for sp in per.values() for r in sp.values()),
                   None)
    b = any_run["budget"] if any_run else {"epochs": 0, "epoch_windows": 0, "batch_size": 1}
    steps = b["epochs"] * b["epoch_windows"] // b["batch_size"]
    out = ["<a id=\"ablation\"></a>Ablation (issue 11, item 4; the paper's Table I): the "
           "agent read-out on each trunk, and the agent-only head, every run at one budget of "
           f"{b['epochs']} epochs x {b['epoch_windows']} training windows (batch "
           f"{b['batch_size']}: {steps}"
           " optimiser steps), the epoch with the lowest val ADE kept, evaluated on the split's "
           "test files (`scripts/ablation_readout.sh`, then `python scripts/ablation_table.py "
           "--collect`; numbers in docs/ablation.json). A smaller budget than the shipped "
           "models' (42 min per run), so the rows compare the parts, not the product. Two "
           "seeds: mean ± half the range. ADE / FDE in metres.", ""]
    fp32 = sorted(f"{row} {split} seed {seed}" for row, per in data.items()
                  for split, sp in per.items() for seed, r in sp.items()
                  if "--bf16" not in r["command"].split())
    if fp32:
        out[0] += (" Every run trained with bf16 autocast (`--bf16`) except, in fp32 (a CPU "
                   "without bf16 units, README \"Training\"): " + ", ".join(fp32) + ".")
    out += table(data, "ade", "fde", cv)
    out += ["", "The same runs on the interaction subset (agents with another agent within "
            "1.5 m at the last observed step):", ""]
    out += table(data, "ade_interact", "fde_interact", cv)
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--collect", action="store_true",
                    help="read runs/abl-*/export into docs/ablation.json first")
    args = ap.parse_args()
    if args.collect:
        old = json.loads(JSON.read_text()) if JSON.is_file() else {}
        JSON.write_text(json.dumps(merge(old, collect()), indent=1) + "\n")
    data = json.loads(JSON.read_text())
    acc = ROOT / "docs" / "accuracy.json"
    cv = json.loads(acc.read_text())["models"].get("cv") if acc.is_file() else None
    print(markdown(data, cv))


if __name__ == "__main__":
    main()
