"""Replay the leave-one-out test windows through POST /predict and score the answers.

    .venv/bin/python scripts/predict_replay.py [--model ssp-{split}] [--splits eth,...]
        [--windows 0] [--json docs/predict_replay.json]

Runs the real service in process (``create_app`` + FastAPI's TestClient: parsing, tiling,
batching, the model, fallbacks and the response exactly as ``make serve``), one request per
protocol window with every agent observed at its last step (``scene_id`` = the recording's view,
so the raster sits where ``ssp eval`` puts it), and scores the protocol agents' answers: ADE/FDE
(metres), the share answered by a fallback, and, where the answer carries covariances, the
calibration (:func:`ssp.core.calibration.report`). ``{split}`` in ``--model`` is replaced by each
split's name (``ssp-{split}``: each split's own model). ``--windows N`` takes a fixed random subset
of N windows per split (0 = all).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from ssp.core.calibration import report
from ssp.core.constants import OBS_STEPS
from ssp.data.ethucy import SPLITS
from ssp.data.windows import windows_for_split
from ssp.evaluation.benchmark import displacement_errors
from ssp.training.loop import subsample

ROOT = Path(__file__).resolve().parent.parent


def replay_split(client: TestClient, model: str, split: str, n_windows: int) -> dict:
    """Score one split's test windows answered by ``model`` through /predict."""
    windows = subsample(windows_for_split(split, "test", protocol=True), n_windows)
    errs, covs, fallback = [], [], []
    for w in windows:
        rows = np.nonzero(np.isfinite(w.tracks[:, OBS_STEPS - 1]).all(-1))[0]
        agents = []
        for r in rows:
            obs = w.obs[r]
            ok = np.isfinite(obs).all(-1)
            agents.append({"id": str(r), "positions": obs[ok].round(6).tolist()})
        # steps missing inside the history would need timestamps; protocol agents have none
        body = {"model": model, "scenes": [{"scene_id": w.view, "agents": agents}]}
        res = client.post("/predict", json=body)
        if res.status_code != 200:
            raise RuntimeError(f"{split} frame {w.frame0}: {res.status_code} {res.text[:300]}")
        out = {a["id"]: a for a in res.json()["scenes"][0]["agents"]}
        for r in np.nonzero(w.eval_mask)[0]:
            a = out[str(r)]
            errs.append(np.asarray(a["positions"]) - w.fut[r])
            fallback.append(a["source"] == "fallback")
            if a.get("covariance") is not None:
                covs.append(np.asarray(a["covariance"]))
    err = np.stack(errs)
    d = displacement_errors(err, np.zeros_like(err))  # [agents, 12] metres
    res = {"ade": float(d.mean()), "fde": float(d[:, -1].mean()), "windows": len(windows),
           "agents": len(err), "fallback": float(np.mean(fallback))}
    if len(covs) == len(err):
        res.update(report(err, np.stack(covs)))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="ssp-{split}")
    ap.add_argument("--splits", default=",".join(SPLITS))
    ap.add_argument("--windows", type=int, default=0, help="windows per split (0 = all)")
    ap.add_argument("--store", default=str(ROOT / "model_store"))
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    splits = [s for s in args.splits.split(",") if s]
    names = sorted({args.model.format(split=s) for s in splits})
    settings = Settings(model_store=Path(args.store), load_models=",".join(names),
                        default_model=names[0], background_load=False,
                        max_agents_per_scene=4096)
    results = {}
    with TestClient(create_app(settings), raise_server_exceptions=True) as client:
        for s in splits:
            results[s] = {"model": args.model.format(split=s),
                          **replay_split(client, args.model.format(split=s), s, args.windows)}
            print(json.dumps({s: results[s]}), flush=True)
    rows = list(results.values())
    results["average"] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]
                          if k not in ("model", "windows", "agents")}
    print(json.dumps({"average": results["average"]}))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
