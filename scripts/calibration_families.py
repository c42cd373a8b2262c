"""Richer calibrations than the served one, fitted on val and scored on test: can any of them
hold both the 50 % and the 90 % ellipse within 5 points? (docs/accuracy.md, "Calibration").

    .venv/bin/python scripts/calibration_families.py   # writes docs/calibration_families.json
                                                       # and prints the Markdown table

Each family is fitted on a split's val files with the shipped model ``ssp-<split>`` and scored
on its test files (share inside the 50 % and 90 % ellipses, mean NLL in nats per point):

* ``served``: what the service returns (``manifest.calibration.model``,
  :func:`ssp.core.calibration.model_covariance`): one factor per step, holding the 90 % ellipse.
* ``speed groups, balanced``: the same blend, but a factor per step *and* per speed group (last
  observed displacement <= 0.05, 0.05-0.2, 0.2-0.4, > 0.4 m per step), each chosen to make the
  larger of the two misses (50 % and 90 %) on that group's val points as small as it can be.
* ``speed-scaled``: the heading-frame covariance of the val errors per unit of
  ``(speed + 0.1 m)^2`` (errors grow with speed: eth's test walkers are twice as fast as
  anything in its val files), blended with the network's covariance at the weight of lowest
  val NLL, then per-step factors holding the 90 % ellipse.

``worst`` is the largest miss of either ellipse over the five splits and the pooled points.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.core.calibration import (
    apply_scales,
    best_blend,
    calibration_block,
    chi2_2,
    coverage,
    cv_covariance,
    heading_moments,
    mahalanobis2,
    model_covariance,
    nll,
)
from ssp.core.tracks import last_two
from ssp.data.ethucy import SPLITS
from ssp.data.windows import load_windows
from ssp.models.ssp.train import view_masks
from ssp.models.ssp.train_readout import modelled_errors

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "calibration_families.json"
SPEED_EDGES_M = (0.05, 0.2, 0.4)  # metres per 0.4 s step
SPEED_OFFSET_M = 0.1
SCALE_GRID = np.exp(np.linspace(np.log(0.02), np.log(50.0), 321))
Q50, Q90 = chi2_2(0.5), chi2_2(0.9)


def speed(obs: np.ndarray) -> np.ndarray:
    """Last observed displacement per agent (metres per step; 0 with one observation)."""
    last, prev = last_two(obs)
    return np.linalg.norm(np.nan_to_num(last - prev), axis=-1)


def miss(d2: np.ndarray) -> np.ndarray:
    """For each factor of :data:`SCALE_GRID`, the larger miss of the two ellipses of ``d2``."""
    c50 = (d2[None, :] <= Q50 * SCALE_GRID[:, None]).mean(1)
    c90 = (d2[None, :] <= Q90 * SCALE_GRID[:, None]).mean(1)
    return np.maximum(np.abs(c50 - 0.5), np.abs(c90 - 0.9))


def speed_groups(val: tuple, test: tuple, block: dict[str, Any]) -> np.ndarray:
    """The served blend with a balanced factor per step and speed group (module docstring)."""
    unscaled = {**block, "scales": None}
    (ev, cv, ov), (_, ct, ot) = val, test
    d2 = mahalanobis2(ev, model_covariance(cv, ov, unscaled))
    gv, gt = np.digitize(speed(ov), SPEED_EDGES_M), np.digitize(speed(ot), SPEED_EDGES_M)
    factors = np.ones((len(SPEED_EDGES_M) + 1, ev.shape[1]))
    for g in range(len(factors)):
        if (gv == g).sum() >= 50:
            factors[g] = [SCALE_GRID[np.argmin(miss(d2[gv == g, t]))] for t in range(ev.shape[1])]
    return model_covariance(ct, ot, unscaled) * factors[gt][..., None]


def speed_scaled(val: tuple, test: tuple) -> np.ndarray:
    """The speed-scaled blend (module docstring), weight by val NLL, 90 % factors per step:
    the heading-frame moments of the val errors per unit of ``f = (speed + offset)^2``, served
    as the constant-velocity covariance of those moments times each agent's ``f``."""
    (ev, cv, ov), (_, ct, ot) = val, test
    fv, ft = ((speed(o) + SPEED_OFFSET_M) ** 2 for o in (ov, ot))
    shape = {**heading_moments(ov, ev / np.sqrt(fv)[:, None, None]), "scales": None}
    base_v, base_t = (cv_covariance(o, shape, ev.shape[1], scaled=False) * f[:, None, None]
                      for o, f in ((ov, fv), (ot, ft)))
    best = best_blend(ev, cv, base_v)
    return apply_scales(ct + best["lambda"] * base_t, best["scales"])


def scores(err: np.ndarray, cov: np.ndarray) -> dict[str, float]:
    return {"cover50": coverage(err, cov, 0.5), "cover90": coverage(err, cov, 0.9),
            "nll": float(nll(err, cov).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fams = ("served", "speed groups, balanced", "speed-scaled")
    out: dict[str, dict[str, dict]] = {f: {} for f in fams}
    pooled: dict[str, list] = {f: [] for f in fams}
    for split in SPLITS:
        model_dir = ROOT / "model_store" / f"ssp-{split}"
        man = json.loads((model_dir / "manifest.json").read_text())
        model = torch.jit.load(str(model_dir / "model.pt"), map_location="cpu")
        val, test = (modelled_errors(model, load_windows(split, part, None, protocol=True),
                                     view_masks(man["uses_semantics"]))
                     for part in ("val", "test"))
        block = calibration_block(man.get("calibration"))
        covs = {"served": model_covariance(test[1], test[2], block),
                "speed groups, balanced": speed_groups(val, test, block),
                "speed-scaled": speed_scaled(val, test)}
        for f, cov in covs.items():
            out[f][split] = scores(test[0], cov)
            pooled[f].append((test[0], cov))
    for f in fams:
        out[f]["pooled"] = scores(np.concatenate([e for e, _ in pooled[f]]),
                                  np.concatenate([c for _, c in pooled[f]]))
        out[f]["worst"] = max(max(abs(r["cover50"] - 0.5), abs(r["cover90"] - 0.9))
                              for r in out[f].values())
    OUT.write_text(json.dumps(out, indent=1) + "\n")
    print(markdown(out))


def markdown(out: dict[str, dict]) -> str:
    names = [*SPLITS, "pooled"]
    lines = ["| calibration (fitted on val) | " + " | ".join(names) + " | worst miss |",
             "|---|" + "---|" * len(names) + "---:|"]
    for fam, rows in out.items():
        cells = [f"{rows[s]['cover50']:.3f} / {rows[s]['cover90']:.3f} / {rows[s]['nll']:.2f}"
                 for s in names]
        lines.append(f"| {fam} | " + " | ".join(cells) + f" | {rows['worst']:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
