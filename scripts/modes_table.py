"""The modes' tables (docs/accuracy.md, "Modes") from the manifests, and the reliability plot.

    .venv/bin/python scripts/modes_table.py [--readme]
    # docs/modes.json, docs/modes_reliability.png; --readme: README.md's best-of-K table too

Every number is the ``modes.metrics`` that ``ssp export`` measured into ``model_store/ssp-<split>``
(the split's test files; the val files for ``ssp-all``) with the code of ``ssp eval --method
model --model model_store/ssp-<split> --modes``, which re-measures them and prints the largest
difference. :func:`markdown` is what ``scripts/accuracy_table.py`` prints.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
JSON = ROOT / "docs" / "modes.json"
PNG = ROOT / "docs" / "modes_reliability.png"
SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
KS = (1, 5, 6, 20)
# Published best-of-20 (minADE20 / minFDE20, metres) on the same leave-one-out splits: (name,
# source, per split or None, average, note)
PUBLISHED = (
    ("Social-GAN", "Gupta et al., CVPR 2018", None, (0.61, 1.21), ""),
    ("Social-STGCNN", "Mohamed et al., CVPR 2020",
     ((0.64, 1.11), (0.49, 0.85), (0.44, 0.79), (0.34, 0.53), (0.30, 0.48)), (0.44, 0.75), ""),
    ("Trajectron++, future-frame leak fixed", "Salzmann et al., ECCV 2020; rerun in its "
     "repository's issue 53", None, (0.32, 0.55), "about"),
    ("PECNet", "Mangalam et al., ECCV 2020", None, (0.29, 0.48),
     "chooses among goals with the true endpoint"),
    ("AgentFormer", "Yuan et al., ICCV 2021", None, (0.23, 0.39), ""),
    ("MemoNet", "Xu et al., CVPR 2022", None, (0.21, 0.35), ""),
    ("EqMotion", "Xu et al., CVPR 2023", None, (0.21, 0.35), ""),
    ("Trajectron++ (as published)", "Salzmann et al., ECCV 2020", None, (0.19, 0.41),
     "LEAKS future frames (np.gradient velocities): not comparable"),
    ("MID", "Gu et al., CVPR 2022", None, (0.21, 0.38),
     "LEAKS future frames (Trajectron++'s preprocessing): not comparable"),
)


def collect() -> dict[str, Any]:
    """Per model (``ssp-<split>``, ``ssp-all``) its ``modes`` block without the val rows."""
    out: dict[str, Any] = {}
    for split in (*SPLITS, "all"):
        m = json.loads((ROOT / "model_store" / f"ssp-{split}" / "manifest.json").read_text())
        block = m.get("modes")
        if not block or "metrics" not in block:
            continue
        part, res = next(iter(block["metrics"].items()))
        out[split] = {"part": part, "metrics": res, "calibration": block["calibration"],
                      "val": block.get("val"), "val_raw": block.get("val_raw"),
                      "epoch": block["training"]["epoch"],
                      "command": block["training"]["command"],
                      "single_gaussian_nll": (m.get("metrics") or {}).get("test", {}).get("nll")}
    return out


def _avg(data: dict[str, Any], key: str) -> float:
    return float(np.mean([data[s]["metrics"][key] for s in SPLITS]))


def pooled_coverage(data: dict[str, Any]) -> list[float]:
    """HDR coverage over every test point of the five splits (each split weighted by its
    agents: every agent has 12 points)."""
    w = np.array([data[s]["metrics"]["agents"] for s in SPLITS], float)
    cov = np.array([data[s]["metrics"]["hdr_coverage"] for s in SPLITS])
    return list((w[:, None] * cov).sum(0) / w.sum())


def pooled_ece(data: dict[str, Any], k: int) -> float:
    """Top-mode ECE over every test agent of the five splits (from the reliability rows)."""
    rows = [r for s in SPLITS for r in data[s]["metrics"][f"reliability_{k}"]]
    bins: dict[float, list[float]] = {}
    for r in rows:
        b = bins.setdefault(r["lo"], [0.0, 0.0, 0.0])
        b[0] += r["n"]
        b[1] += r["n"] * r["confidence"]
        b[2] += r["n"] * r["accuracy"]
    n = sum(b[0] for b in bins.values())
    return float(sum(abs(b[2] - b[1]) for b in bins.values()) / n)


def _pair(m: dict[str, Any], k: int, suffix: str = "") -> str:
    return f"{m[f'min_ade_{k}{suffix}']:.3f} / {m[f'min_fde_{k}{suffix}']:.3f}"


def markdown(data: dict[str, Any]) -> str:
    """The "Modes" section of docs/accuracy.md."""
    ok = all(s in data for s in SPLITS)
    lines = ["| method, best of K (minADE_K / minFDE_K, m) | " + " | ".join(SPLITS)
             + " | average |", "|---|" + "---|" * (len(SPLITS) + 1)]
    if ok:
        for k in KS:
            avg = f"{_avg(data, f'min_ade_{k}'):.3f} / {_avg(data, f'min_fde_{k}'):.3f}"
            lines.append(f"| SSP modes, K = {k} | " + " | ".join(
                _pair(data[s]["metrics"], k) for s in SPLITS) + f" | {avg} |")
        top = " | ".join(f"{data[s]['metrics']['top_level_ade']:.3f} / "
                         f"{data[s]['metrics']['top_level_fde']:.3f}" for s in SPLITS)
        lines.append(f"| SSP top-level positions (the read-out, single best) | {top} | "
                     f"{_avg(data, 'top_level_ade'):.3f} / {_avg(data, 'top_level_fde'):.3f} |")
    for name, src, per, avg, note in PUBLISHED:
        cells = " | ".join(f"{a:.2f} / {f:.2f}" for a, f in per) if per else " | " * 4
        tag = f" ({note})" if note else ""
        lines.append(f"| {name}, best of 20 ({src}){tag} | {cells} | "
                     f"{'~' if note == 'about' else ''}{avg[0]:.2f} / {avg[1]:.2f} |")
    if not ok:
        return "\n".join(lines)
    lines += ["", "| split | brier-minFDE6 | miss rate minFDE6 > 1 m | > 2 m | minADE6 / minFDE6 "
              "interaction | minADE20 / minFDE20 interaction | mixture NLL | single Gaussian NLL "
              "| top-mode ECE K=6 | K=20 | temperature |", "|---" * 11 + "|"]
    for s in SPLITS:
        m, c = data[s]["metrics"], data[s]["calibration"]
        lines.append(f"| {s} | {m['brier_min_fde_6']:.3f} | {m['miss_rate_6_1m']:.3f} | "
                     f"{m['miss_rate_6_2m']:.3f} | {_pair(m, 6, '_interact')} | "
                     f"{_pair(m, 20, '_interact')} | {m['nll']:.2f} | "
                     f"{data[s]['single_gaussian_nll']:.2f} | {m['top_mode_ece_6']:.3f} | "
                     f"{m['top_mode_ece_20']:.3f} | {c['temperature']:.3g} |")
    lines.append(f"| average / pooled | {_avg(data, 'brier_min_fde_6'):.3f} | "
                 f"{_avg(data, 'miss_rate_6_1m'):.3f} | {_avg(data, 'miss_rate_6_2m'):.3f} | "
                 f" |  | {_avg(data, 'nll'):.2f} |  | {pooled_ece(data, 6):.3f} (pooled) | "
                 f"{pooled_ece(data, 20):.3f} (pooled) |  |")
    levels = data[SPLITS[0]]["metrics"]["hdr_levels"]
    lines += ["", "| HDR coverage at level | " + " | ".join(f"{v:.1f}" for v in levels) + " |",
              "|---|" + "---|" * len(levels)]
    for s in SPLITS:
        lines.append(f"| {s} | " + " | ".join(f"{v:.3f}" for v in
                                               data[s]["metrics"]["hdr_coverage"]) + " |")
    lines.append("| pooled | " + " | ".join(f"{v:.3f}" for v in pooled_coverage(data)) + " |")
    if "all" in data:
        m = data["all"]["metrics"]
        lines += ["", f"ssp-all (scored on the val files of every scene, it has no held-out "
                  f"scene): best of 6 {_pair(m, 6)}, best of 20 {_pair(m, 20)}, mixture NLL "
                  f"{m['nll']:.2f}, top-mode ECE {m['top_mode_ece_6']:.3f} (K=6), HDR coverage "
                  f"at 0.5 / 0.9 {m['hdr_coverage'][4]:.3f} / {m['hdr_coverage'][8]:.3f}."]
    return "\n".join(lines)


def plot(data: dict[str, Any]) -> None:
    """docs/modes_reliability.png: the top mode's reliability (K = 6) and the HDR coverage
    per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.5))
    for s in SPLITS:
        rows = data[s]["metrics"]["reliability_6"]
        a.plot([r["confidence"] for r in rows], [r["accuracy"] for r in rows], "o-", label=s)
        lv = data[s]["metrics"]["hdr_levels"]
        b.plot(lv, data[s]["metrics"]["hdr_coverage"], "o-", label=s)
    b.plot(lv, pooled_coverage(data), "k-", lw=2.5, label="pooled")
    for ax in (a, b):
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    a.set_xlabel("top mode's probability (K = 6, binned)")
    a.set_ylabel("share of agents whose closest mode it is")
    a.set_title("Top-mode reliability, test splits")
    b.set_xlabel("HDR level")
    b.set_ylabel("share of true points inside")
    b.set_title("Highest-density-region coverage, test splits")
    fig.tight_layout()
    fig.savefig(PNG, dpi=90)


README_BEGIN, README_END = "<!-- modes-table -->", "<!-- /modes-table -->"


def update_readme(data: dict[str, Any]) -> None:
    """README.md's block between :data:`README_BEGIN` and :data:`README_END`: the best-of-K
    table (the first table of :func:`markdown`)."""
    readme = ROOT / "README.md"
    text = readme.read_text()
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    table = markdown(data).split("\n\n", 1)[0]
    readme.write_text(f"{head}{README_BEGIN}\n{table}\n{README_END}{tail}")


def main() -> None:
    import sys

    data = collect()
    JSON.write_text(json.dumps(data, indent=1) + "\n")
    if all(s in data for s in SPLITS):
        plot(data)
    if "--readme" in sys.argv[1:]:
        update_readme(data)
    print(markdown(data))


if __name__ == "__main__":
    main()
