"""The ``oracle`` method of ``ssp eval``: ground-truth futures encoded into SSP's fields
(:func:`ssp.models.ssp.fields.encode_targets`) and decoded by the real decoder, the ceiling of
the representation (flags ``lost`` and ``crowded``; the evaluation adds ``chained`` and
``swapped``, :func:`ssp.evaluation.benchmark.evaluate_windows`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ssp.core.baselines import constant_velocity
from ssp.core.constants import OBS_STEPS, PRED_STEPS
from ssp.core.geometry import DEFAULT_SPEC, RasterSpec
from ssp.data.ethucy import data_dir, view_window
from ssp.data.windows import SceneWindow
from ssp.evaluation.benchmark import CROWD_M, MethodOutput, crowded, cv_method
from ssp.models.ssp.decoder import STATUS_LOST, DecoderConfig, decode
from ssp.models.ssp.fields import encode_targets

log = logging.getLogger(__name__)

ORACLE_AGENTS = ("all", "eval")
ORACLE_FUTURES = ("truth", "cv")


class OracleMethod:
    """Encode the ground-truth future into fields and decode them with the real decoder.

    Per window: the view's fixed raster window; targets from all agents of the window (last
    observation = step 7, NaN for agents not listed then). ``agents="all"`` (default) decodes
    every agent with a step-7 observation, as the service and ``--method model`` do, so agents
    compete for peaks as they would in production; ``"eval"`` decodes only the eval agents (an
    eval agent may then take the free peak of an undecoded neighbour: a pessimistic ceiling).
    Chains start at step 7, step 6 gives the continuation velocity of lost agents. Rows not
    decoded are constant velocity (not scored).

    ``future="cv"`` encodes each agent's constant-velocity extrapolation (of agents observed at
    step 7) instead of the ground truth: how well the representation carries constant velocity.

    Flags: ``lost`` (decoder status) and ``crowded`` (another agent of the window is within
    :data:`CROWD_M` of the agent at some step 7..19 in the ground truth).
    """

    def __init__(self, root: str | Path | None = None, cfg: DecoderConfig | None = None,
                 spec: RasterSpec = DEFAULT_SPEC, agents: str = "all", future: str = "truth"
                 ) -> None:
        if agents not in ORACLE_AGENTS:
            raise ValueError(f"agents must be one of {ORACLE_AGENTS}, got {agents!r}")
        if future not in ORACLE_FUTURES:
            raise ValueError(f"future must be one of {ORACLE_FUTURES}, got {future!r}")
        self.future = future
        self.root = data_dir(root)
        self.cfg = cfg if cfg is not None else DecoderConfig()
        self.spec = spec
        self.agents = agents

    def run(self, windows: list[SceneWindow]) -> MethodOutput:
        preds = cv_method(windows)
        lost_flags: list[np.ndarray] = []
        crowded_flags: list[np.ndarray] = []
        for w, pred in zip(windows, preds, strict=True):
            win = view_window(w.view, self.root, self.spec)
            cells = win.world_to_cell(w.tracks)  # [M, 20, 2]
            fut = cells[:, OBS_STEPS:]
            if self.future == "cv":
                fut = win.world_to_cell(constant_velocity(w.tracks[:, :OBS_STEPS], PRED_STEPS))
                fut[~np.isfinite(cells[:, OBS_STEPS - 1]).all(-1)] = np.nan
            loc, assoc = encode_targets(cells[:, OBS_STEPS - 1], fut, self.spec.field_size)
            if self.agents == "all":
                sel = np.isfinite(w.tracks[:, OBS_STEPS - 1]).all(-1)
            else:
                sel = w.eval_mask
            px = win.world_to_pixel(w.tracks[sel])
            res = decode(loc, assoc, px[:, OBS_STEPS - 1], px[:, OBS_STEPS - 2], self.spec,
                         self.cfg)
            pred[sel] = win.pixel_to_world(res.positions_px)
            lost = np.zeros(w.n_agents, dtype=bool)
            lost[sel] = res.status == STATUS_LOST
            lost_flags.append(lost)
            crowded_flags.append(crowded(w.tracks[:, OBS_STEPS - 1:], CROWD_M))
        return MethodOutput(preds, {"lost": lost_flags, "crowded": crowded_flags})

    def __call__(self, windows: list[SceneWindow]) -> list[np.ndarray]:
        return self.run(windows).predictions
