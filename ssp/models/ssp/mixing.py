"""Training on several datasets at once (the ``world`` and ``lodo-*`` splits of
:mod:`ssp.data.windows`): how an epoch draws its windows, how validation weighs the datasets,
and fine-tuning from an exported model.

* Sampling: an epoch draws ``--epoch-windows`` windows, a share ``--ethucy-share`` of them from
  ETH/UCY and the rest equally from each OpenTraj dataset (uniformly within a dataset, with
  replacement), so the
  large datasets do not crowd out the small ones. A split of one source (ETH/UCY only) keeps the
  plain random permutation.
* Validation: each source's val windows are subsampled on their own (``--val-windows`` for
  ETH/UCY, a third of it per OpenTraj dataset); the selection ADE is the mean of the sources'
  ADEs, each source's own numbers are kept under ``sources``.
* ``--init DIR``: the run starts from the weights of an exported agent read-out (e.g.
  ``model_store/ssp-all``); ``--resume`` of a run directory takes precedence.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ssp.data.windows import SceneWindow, source_of
from ssp.training.loop import subsample

log = logging.getLogger(__name__)


def epoch_order(rng: np.random.Generator, sources: np.ndarray, epoch_windows: int,
                ethucy_share: float) -> np.ndarray:
    """Indices of one epoch's windows (see module docstring); ``sources [n]`` names each
    training window's dataset."""
    n = len(sources)
    names = sorted(set(sources.tolist()))
    if len(names) == 1:
        order = rng.permutation(n)
        return order[:epoch_windows] if epoch_windows else order
    others = [s for s in names if s != "ethucy"]
    share = {s: (1.0 - ethucy_share) / len(others) for s in others}
    if "ethucy" in names:
        share["ethucy"] = ethucy_share
    else:
        share = {s: 1.0 / len(others) for s in others}
    counts = {s: int((sources == s).sum()) for s in names}
    p = np.array([share[s] / counts[s] for s in sources.tolist()])
    p /= p.sum()
    # with replacement: a small dataset keeps its share even when an epoch needs more of its
    # windows than it has
    return rng.choice(n, size=epoch_windows or n, replace=True, p=p)


def source_array(windows: list[SceneWindow]) -> np.ndarray:
    return np.array([source_of(w) for w in windows])


def val_by_source(windows: list[SceneWindow], n: int) -> dict[str, list[SceneWindow]]:
    """Val windows per source, each subsampled on its own (ETH/UCY ``n``, others ``n // 3``)."""
    groups: dict[str, list[SceneWindow]] = {}
    for w in windows:
        groups.setdefault(source_of(w), []).append(w)
    return {s: subsample(ws, n if s == "ethucy" else max(n // 3, 1) if n else 0)
            for s, ws in sorted(groups.items())}


def validate_sources(validate: Callable[[list[SceneWindow]], dict[str, float]],
                     groups: dict[str, list[SceneWindow]]) -> dict[str, Any]:
    """``validate`` per source; with one source its result, else the mean of the sources'
    ADE / FDE / NLL (the selection value) with each source's own under ``sources``."""
    per = {s: validate(ws) for s, ws in groups.items()}
    if len(per) == 1:
        return next(iter(per.values()))
    out: dict[str, Any] = {k: float(np.mean([v[k] for v in per.values()]))
                           for k in ("ade", "fde", "nll")}
    out["agents"] = int(sum(v["agents"] for v in per.values()))
    out["sources"] = per
    return out


def load_init(model: torch.nn.Module, model_dir: str | Path) -> dict[str, str]:
    """Copy the weights of an exported model directory's TorchScript ``model.pt`` into
    ``model`` (every parameter and buffer must match); returns its record for the run's meta."""
    pt = Path(model_dir) / "model.pt"
    scripted = torch.jit.load(str(pt), map_location="cpu")
    state = model.state_dict()
    src = {k: v for k, v in scripted.state_dict().items() if k in state}
    missing = sorted(set(state) - set(src))
    if missing:
        raise ValueError(f"{pt}: no weights for {missing[:5]} ...")
    model.load_state_dict(src)
    log.info("initialised from %s", pt)
    return {"path": str(model_dir), "sha256": hashlib.sha256(pt.read_bytes()).hexdigest()}
