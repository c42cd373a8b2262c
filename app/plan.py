"""Request -> windows: every agent resampled onto the model grid and each scene covered with
raster windows (:func:`plan_request` for ``POST /predict``, :func:`plan_scenes` for both
front ends). CPU work without I/O; the routes run it in the thread pool.

Before any window is planned, :func:`plan_scenes` refuses agents faster than ``MAX_SPEED_M_S``
between observed points, then counts the windows over the whole request.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app import metrics
from app.lean import LeanRequest, from_validated
from app.limits import MAX_ERRORS, mode_errors, speed_errors, window_error
from app.schemas import PredictRequest
from app.settings import Settings
from app.store import Scene, ServedModel
from app.tiling import Histories, resample_flat
from ssp.contracts.predictor import ALL_OUTPUTS, WindowInput
from ssp.core.geometry import Window
from ssp.core.tiling import TooManyWindows, plan_windows, window_members


class PlanError(ValueError):
    """A request that validates but cannot be served as sent (answered as a 422)."""

    def __init__(self, loc: tuple[str | int, ...], msg: str, type_: str,
                 more: list[dict[str, Any]] | None = None) -> None:
        super().__init__(msg)
        self.errors = [{"type": type_, "loc": loc, "msg": msg, "input": None}, *(more or [])]

    @classmethod
    def of(cls, errors: list[dict[str, Any]]) -> PlanError:
        """From errors in pydantic's format (:func:`app.limits.error`), each kept whole (the
        first one's ``ctx`` too)."""
        first = errors[0]
        err = cls(first["loc"], first["msg"], first["type"], errors[1:])
        err.errors[0] = dict(first)
        return err


@dataclass
class ScenePlan:
    """One scene's agents on the model grid, its windows and who is predicted where.

    Attributes:
        assign: ``[N]`` index (within the scene) of the window each agent is predicted from.
        slot: ``[N]`` row of the agent in that window's ``tracks_m``.
    """

    scene_id: str | None
    ids: list[str | int]
    hist: Histories
    windows: list[WindowInput] = field(default_factory=list)
    assign: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    slot: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class RequestPlan:
    scenes: list[ScenePlan]
    items: list[WindowInput]
    groups: list[int]
    agent_count: int
    modes: int = 0
    outputs: frozenset[str] = ALL_OUTPUTS


@dataclass
class _Budget:
    """Raster windows of the whole request: the limit and those planned so far."""

    limit: int
    used: int = 0

    @property
    def left(self) -> int:
        return self.limit - self.used


def _scene_windows(sp: ScenePlan, spec: Any, scene: Scene | None, uses_semantics: bool,
                   margin_m: float, budget: _Budget, index: int, modes: int = 0,
                   outputs: frozenset[str] = ALL_OUTPUTS) -> None:
    last = sp.hist.last_m
    n = len(last)
    assign = np.full(n, -1, np.int64)
    windows: list[Window] = []
    sems: list[np.ndarray | None] = []
    rest = np.ones(n, bool)
    if scene is not None:
        w0: Window = scene.bundle.window
        if w0.spec != spec or scene.semantics.shape[0] != 5:
            raise PlanError(("body", "scenes", index, "scene_id"),
                            f"scene {scene.scene_id!r} does not match the model's raster "
                            f"({w0.spec} vs {spec})", "scene_incompatible")
        inside = w0.contains(last)
        if inside.any():
            windows.append(w0)
            sems.append(scene.semantics if uses_semantics else None)
            assign[inside] = 0
            rest = ~inside
    if rest.any():
        try:
            wp = plan_windows(last[rest], spec, margin_m, budget.left - len(windows))
        except TooManyWindows as e:
            raise PlanError.of([window_error(budget.used + len(windows) + e.needed, budget.limit,
                                             ("body", "scenes", index, "agents"))]) from e
        assign[rest] = wp.assign + len(windows)
        windows.extend(wp.windows)
        sems.extend([None] * len(wp.windows))
    if len(windows) > budget.left:  # the scene's fixed or single window over the budget
        raise PlanError.of([window_error(budget.used + len(windows), budget.limit,
                                         ("body", "scenes", index, "agents"))])
    budget.used += len(windows)
    slot = np.zeros(n, np.int64)
    for w, (window, sem) in enumerate(zip(windows, sems, strict=True)):
        mine = assign == w
        members = window_members(window, sp.hist.tracks_m, mine)
        k = int(mine.sum())
        slot[members[:k]] = np.arange(k)
        sp.windows.append(WindowInput(window, np.take(sp.hist.tracks_m, members, axis=0), sem,
                                      modes, outputs))
    sp.assign, sp.slot = assign, slot


def plan_request(req: LeanRequest | PredictRequest, model: ServedModel,
                 scenes: list[Scene | None], settings: Settings) -> RequestPlan:
    """Resample every agent of a ``POST /predict`` body onto the model grid (from its flat
    arrays, :func:`app.tiling.resample_flat`) and cover each scene with windows
    (:func:`plan_scenes`).

    Raises:
        PlanError: an agent moves faster than ``MAX_SPEED_M_S`` between two observed points
            (checked for every scene before any window is planned), the scenes need more
            windows than ``max_windows_per_request`` together, or a scene bundle does not fit
            the model.
    """
    pred = model.predictor
    lean = req if isinstance(req, LeanRequest) else from_validated(req)
    plans = [ScenePlan(s.scene_id, s.ids,
                       resample_flat(s.flat, s.lengths, s.has_t, s.times, pred.step_s,
                                     pred.obs_steps))
             for s in lean.scenes]
    return plan_scenes(plans, model, scenes, settings, lean.modes, json_answer=True,
                       outputs=lean.outputs)


def plan_scenes(plans: list[ScenePlan], model: ServedModel, scenes: list[Scene | None],
                settings: Settings, modes: int | None = None, json_answer: bool = False,
                outputs: frozenset[str] = ALL_OUTPUTS) -> RequestPlan:
    """Cover each scene (its agents' :class:`Histories` already on the model grid) with
    windows: what ``POST /predict`` and ``POST /v2/models/{name}/infer`` both run.

    Args:
        plans: one per scene, without windows yet (filled in place).
        scenes: per scene, its bundle (``scene_id``) or None.
        modes: ``K`` modes per agent asked for, or None (:func:`app.limits.mode_errors`;
            ``json_answer``: a ``POST /predict`` answer, whose modes are capped).
        outputs: the :data:`ssp.contracts.predictor.OUTPUTS` to compute (positions always
            among them); the windows carry them to the predictor, the plan to the merge.

    Raises:
        PlanError: as :func:`plan_request`; ``loc`` is ``("body", "scenes", i, field)``, or
            ``("body", "modes")`` for modes the model cannot answer.
    """
    pred = model.predictor
    if modes is not None:
        errs = mode_errors(modes, pred.max_modes, model.name, sum(len(p.ids) for p in plans),
                           json_answer)
        if errs:
            raise PlanError.of(errs)
    too_fast: list[dict[str, Any]] = []
    for i, sp in enumerate(plans):
        too_fast += speed_errors(sp.hist.max_speed_m_s, ("body", "scenes", i, "agents"),
                                 MAX_ERRORS + 1 - len(too_fast))
    if too_fast:
        raise PlanError.of(too_fast)
    items: list[WindowInput] = []
    groups: list[int] = []
    budget = _Budget(settings.max_windows_per_request)
    for i, (sp, scene) in enumerate(zip(plans, scenes, strict=True)):
        _scene_windows(sp, pred.spec, scene, model.uses_semantics, settings.window_margin_m,
                       budget, i, modes or 0, outputs)
        items.extend(sp.windows)
        groups.extend([i] * len(sp.windows))
        metrics.SCENE_AGENTS.observe(len(sp.ids))
    return RequestPlan(plans, items, groups, sum(len(p.ids) for p in plans), modes or 0,
                       outputs)


