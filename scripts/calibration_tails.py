"""Why one Gaussian per agent and step cannot hold both the 50 % and the 90 % ellipse: the tails
of the shipped read-out models' errors, measured (docs/accuracy.md, "Calibration").

    .venv/bin/python scripts/calibration_tails.py            # writes docs/calibration_tails.json
                                                              # and prints the Markdown table

For a 2-D Gaussian the squared Mahalanobis distance ``d2`` of the truth is chi-square with two
degrees of freedom whatever the covariance, so its quantiles stand in a fixed ratio:
``q90 / q50 = ln 10 / ln 2 = 3.32``. Rescaling the covariances by a factor per step (the
calibration, :func:`ssp.core.calibration.fit_scales`) moves every ``d2`` of a step by the same
factor and leaves that ratio unchanged; so when the models' ``d2`` have a ratio well above 3.32,
no calibration of this form can put both the 50 % and the 90 % share within 5 points of
nominal. Printed per split, for the val files (where the calibration is fitted) and the test
files: the median over the 12 steps of ``q90 / q50`` of ``d2`` under the network's own
covariances, and under the served ones (``manifest.calibration``'s blend) for all agents,
moving agents and standing ones (last observed displacement <= 0.05 m per step, about
0.12 m/s), and the share of standing agents.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from ssp.core.calibration import calibration_block, mahalanobis2, model_covariance
from ssp.data.ethucy import SPLITS
from ssp.data.windows import load_windows
from ssp.models.ssp.train import view_masks
from ssp.models.ssp.train_readout import modelled_errors

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "calibration_tails.json"
GAUSSIAN_RATIO = math.log(10.0) / math.log(2.0)
STANDING_M = 0.05  # metres per 0.4 s step


def ratio(d2: np.ndarray) -> float:
    """Median over steps of ``q90 / q50`` of ``d2 [n, T]`` (NaN with under 20 agents)."""
    if len(d2) < 20:
        return float("nan")
    return float(np.median(np.quantile(d2, 0.9, axis=0) / np.quantile(d2, 0.5, axis=0)))


def tails(model: torch.jit.ScriptModule, split: str, part: str, manifest: dict
          ) -> dict[str, float]:
    """The ratios for the network's own covariances and for the served ones (the blend of
    ``manifest.calibration``; its per-step factors do not change a ratio)."""
    windows = load_windows(split, part, None, protocol=True)
    err, cov, obs = modelled_errors(model, windows, view_masks(manifest["uses_semantics"]))
    served = model_covariance(cov, obs, calibration_block(manifest.get("calibration")))
    d2 = mahalanobis2(err, served)
    standing = np.linalg.norm(np.nan_to_num(obs[:, -1] - obs[:, -2]), axis=-1) <= STANDING_M
    return {"network": ratio(mahalanobis2(err, cov)), "all": ratio(d2),
            "moving": ratio(d2[~standing]), "standing": ratio(d2[standing]),
            "standing_share": float(standing.mean()), "agents": int(len(d2))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out: dict[str, dict] = {}
    for split in SPLITS:
        model_dir = ROOT / "model_store" / f"ssp-{split}"
        man = json.loads((model_dir / "manifest.json").read_text())
        model = torch.jit.load(str(model_dir / "model.pt"), map_location="cpu")
        out[split] = {part: tails(model, split, part, man)
                      for part in ("val", "test")}
    OUT.write_text(json.dumps({"gaussian_ratio": GAUSSIAN_RATIO, "splits": out}, indent=1)
                   + "\n")
    print(markdown(out))


def markdown(out: dict[str, dict]) -> str:
    lines = ["| split | files | network's own | served: all | moving | standing | "
             "standing share | agents |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for split, parts in out.items():
        for part, r in parts.items():
            lines.append(f"| {split} | {part} | {r['network']:.1f} | {r['all']:.1f} | "
                         f"{r['moving']:.1f} | {r['standing']:.1f} | "
                         f"{r['standing_share']:.2f} | {r['agents']} |")
    g = f"{GAUSSIAN_RATIO:.2f}"
    lines.append(f"| (a Gaussian) | | {g} | {g} | {g} | {g} | | |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
