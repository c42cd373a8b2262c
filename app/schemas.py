"""Request and response bodies (pydantic v2).

Static rules live here (numbers strictly typed: no strings or booleans; finite coordinates
within +-1e5 m, at least one position, timestamps as many as positions and strictly increasing
by at least 1 ms, unique agent ids per scene, at least one agent and one scene, non-empty names);
the bounds are constants of :mod:`app.limits`, whose count-based functions check the limits
that are settings in the same error format. Every violation answers FastAPI's 422
``{"detail": [{"loc", "msg", "type"}]}`` with ``loc`` naming the field.

Validation stops at the first invalid agent of each scene and the first invalid point (or
timestamp) of each agent (``fail_fast``), so an invalid body costs no more than a valid one and
its errors are few (a body of 100k bad coordinates took seconds to list them all).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, NotRequired

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainValidator,
    Strict,
    TypeAdapter,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
)
from pydantic_core import PydanticCustomError
from typing_extensions import TypedDict

from app.limits import (
    MAX_ABS_COORD_M,
    MAX_ABS_TIME_S,
    MAX_INT_ID,
    MAX_MODE_ROWS,
    MAX_MODES,
    MAX_NAME_CHARS,
    MIN_TIME_STEP_S,
    Limits,
    count_errors,
)

# Strict: a JSON number (integer or float), never a string ("1") or a boolean.
Coord = Annotated[float, Strict(),
                  Field(allow_inf_nan=False, ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M)]
Point = tuple[Coord, Coord]
Time = Annotated[float, Strict(),
                 Field(allow_inf_nan=False, ge=-MAX_ABS_TIME_S, le=MAX_ABS_TIME_S)]


def check_agent_id(v: Any) -> str | int:
    """An agent id as sent: a string of 1..MAX_NAME_CHARS characters or a JSON integer within
    +-MAX_INT_ID (what many trackers send); never a boolean or a float. Echoed unchanged."""
    if type(v) is str:
        if not v:
            raise PydanticCustomError("string_too_short",
                                      "String should have at least 1 character",
                                      {"min_length": 1})
        if len(v) > MAX_NAME_CHARS:
            raise PydanticCustomError("string_too_long",
                                      "String should have at most {max_length} characters",
                                      {"max_length": MAX_NAME_CHARS})
        return v
    if type(v) is int and -MAX_INT_ID <= v <= MAX_INT_ID:
        return v
    raise PydanticCustomError(
        "agent_id_type",
        "an agent id is a string of 1 to {max_length} characters or an integer within "
        "+-(2**63 - 1); got {kind}", {"max_length": MAX_NAME_CHARS, "kind": type(v).__name__})


AgentId = Annotated[str | int, PlainValidator(check_agent_id), WithJsonSchema({
    "anyOf": [{"type": "string", "minLength": 1, "maxLength": MAX_NAME_CHARS},
              {"type": "integer", "minimum": -MAX_INT_ID, "maximum": MAX_INT_ID}],
    "description": "A string or an integer, unique within the scene (7 and \"7\" are the "
                   "same agent); echoed in the answer exactly as sent."})]


class AgentIn(BaseModel):
    """One tracked agent: its observed positions, oldest first, the last one "now"."""

    model_config = ConfigDict(extra="forbid")

    id: AgentId
    positions: list[Point] = Field(
        min_length=1, fail_fast=True,
        description="[[x, y], ...] metres, oldest first, the last one 'now'. 1..8 usable points "
                    "after resampling; longer histories are cut to the newest.")
    timestamps: Annotated[list[Time], Field(fail_fast=True)] | None = Field(
        None,
        description="Seconds, strictly increasing by at least 1 ms, one per position (any "
                    "rate, gaps allowed). Without them the positions are taken one model step "
                    "(0.4 s) apart.")

    @field_validator("timestamps")
    @classmethod
    def _check_timestamps(cls, v: list[float] | None, info: ValidationInfo
                          ) -> list[float] | None:
        if v is None:
            return v
        positions = info.data.get("positions")
        if positions is not None and len(v) != len(positions):
            raise PydanticCustomError(
                "timestamps_length",
                "timestamps has {got} values but positions has {want}; they must match",
                {"got": len(v), "want": len(positions)})
        for i in range(1, len(v)):
            if not v[i] > v[i - 1]:
                raise PydanticCustomError(
                    "timestamps_not_increasing",
                    "timestamps must be strictly increasing (index {i}: {b} after {a})",
                    {"i": i, "a": v[i - 1], "b": v[i]})
            if not v[i] - v[i - 1] >= MIN_TIME_STEP_S:
                raise PydanticCustomError(
                    "timestamps_too_close",
                    "timestamps must be at least {min_step} s apart (index {i}: {b} after {a})",
                    {"i": i, "a": v[i - 1], "b": v[i], "min_step": MIN_TIME_STEP_S})
        return v


class SceneIn(BaseModel):
    """The agents of one scene, predicted together (they see each other)."""

    model_config = ConfigDict(extra="forbid")

    scene_id: str | None = Field(
        None, min_length=1, max_length=MAX_NAME_CHARS,
        description="A scene of the model store (GET /v1/scenes): its window placement and "
                    "semantic map are used. Without it the service places the window(s).")
    agents: list[AgentIn] = Field(min_length=1, fail_fast=True)

    @field_validator("agents")
    @classmethod
    def _unique_ids(cls, v: list[AgentIn]) -> list[AgentIn]:
        seen: dict[str, int] = {}
        for j, a in enumerate(v):
            key = str(a.id)  # 7 and "7" are one agent
            if key in seen:
                raise PydanticCustomError(
                    "duplicate_agent_id",
                    "agent id '{id}' appears more than once in the scene (agents {first} and "
                    "{index})", {"id": key, "first": seen[key], "index": j})
            seen[key] = j
        return v


_ETH_WALKERS = [
    {"id": "2", "positions": [[8.73, 6.34], [7.94, 6.5], [7.17, 6.62], [6.47, 6.68],
                              [5.86, 6.82], [5.24, 6.98], [4.87, 7.16], [4.51, 7.58]]},
    {"id": "3", "positions": [[11.03, 6.84], [10.21, 6.81], [9.36, 6.85], [8.59, 6.85],
                              [7.78, 6.84], [6.96, 6.84], [6.29, 7.0], [5.62, 7.1]]},
    {"id": "new", "positions": [[2.0, 3.0]]}]

#: The request bodies shown (and sent by "Try it out") in /docs: each answers 200 from the
#: shipped models as it is (tests/app/test_openapi_examples.py posts every one).
PREDICT_EXAMPLES: dict[str, dict[str, Any]] = {
    "eth": {"summary": "Walkers of the ETH recording in the eth scene's frame",
            "value": {"scenes": [{"scene_id": "eth", "agents": _ETH_WALKERS}]}},
    "own_frame": {"summary": "Your own metric frame, integer ids, a named model",
                  "value": {"model": "ssp-all", "scenes": [{"agents": [
                      {"id": 7, "positions": [[1.0, 2.0], [1.4, 2.0], [1.8, 2.1], [2.2, 2.1]]},
                      {"id": 8, "positions": [[4.0, 0.0], [4.0, 0.5], [4.1, 1.0]]}]}]}},
    "modes": {"summary": "Six weighted modes per agent (models with modes: max_modes)",
              "value": {"modes": 6, "scenes": [{"scene_id": "eth", "agents": _ETH_WALKERS}]}},
    "timestamps": {"summary": "A tracker at 10 Hz: timestamps in seconds, resampled to 0.4 s",
                   "value": {"scenes": [{"agents": [
                       {"id": "t1", "positions": [[0.0, 0.0], [0.12, 0.01], [0.25, 0.02],
                                                  [0.37, 0.02], [0.5, 0.03]],
                        "timestamps": [100.0, 100.1, 100.2, 100.3, 100.4]}]}]}},
}


class PredictRequest(BaseModel):
    """Body of ``POST /predict``: the observed tracks of every agent of one or more scenes,
    in metres."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=(), json_schema_extra={
        "examples": [e["value"] for e in PREDICT_EXAMPLES.values()]})

    model: str | None = Field(None, min_length=1, max_length=MAX_NAME_CHARS,
                              description="Model name (GET /v1/models); absent or null: the "
                                          "service's default model (an empty string is "
                                          "refused).")
    scenes: list[SceneIn] = Field(min_length=1)
    modes: Annotated[int, Strict()] | None = Field(
        None, ge=1, le=MAX_MODES,
        description=f"K: answer every agent with K weighted modes as well (1..{MAX_MODES}, at "
                    "most the model's max_modes; GET /v1/models/{name}). Only for models with "
                    f"modes; K x agents of the request at most {MAX_MODE_ROWS}. Absent or null: "
                    "the answer without modes.")
    outputs: list[Literal["positions", "confidence", "covariance"]] | None = Field(
        None, description=(
            "What each agent's answer holds: any of positions, confidence and covariance, "
            "positions always among them, each once, in any order (the answer keeps its own "
            "order). Outputs not asked for are neither computed nor sent. Absent or null: all "
            "three."))

    @field_validator("outputs")
    @classmethod
    def _outputs_hold_positions(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        twice = sorted({o for o in v if v.count(o) > 1})
        if twice:
            raise ValueError(f"{', '.join(map(repr, twice))} is requested more than once")
        if "positions" not in v:
            raise ValueError("outputs must hold 'positions'")
        return v


class _AgentShape(TypedDict, total=False):
    __pydantic_config__ = ConfigDict(extra="ignore")  # type: ignore[misc]


class _SceneShape(TypedDict):
    __pydantic_config__ = ConfigDict(extra="ignore")  # type: ignore[misc]
    agents: Annotated[list[_AgentShape], Field(fail_fast=True)]


class _RequestShape(TypedDict):
    __pydantic_config__ = ConfigDict(extra="ignore")  # type: ignore[misc]
    model: NotRequired[Any]
    modes: NotRequired[Any]
    outputs: NotRequired[Any]
    scenes: Annotated[list[_SceneShape], Field(fail_fast=True)]


REQUEST_SHAPE = TypeAdapter(_RequestShape)
"""The outline of a ``POST /predict`` body: ``{"model"?, "scenes": [{"agents": [{...}]}]}``,
each agent only checked to be an object (its fields are skipped, not parsed into Python
objects): what the counts need, at about half the cost of a full validation. Its errors are
errors of :class:`PredictRequest` too."""


def shape_counts(shape: dict[str, Any]) -> list[int]:
    """Agents per scene of a :data:`REQUEST_SHAPE` result."""
    return [len(s["agents"]) for s in shape["scenes"]]


def limit_errors(req: PredictRequest, limits: Limits) -> list[dict[str, Any]]:
    """Errors for the configurable limits of a validated request (see
    :func:`app.limits.count_errors`, which works from the counts alone)."""
    return count_errors([len(s.agents) for s in req.scenes], limits)


# -- responses ----------------------------------------------------------------------------

class ModelRef(BaseModel):
    """The model that answered."""

    model_config = ConfigDict(protected_namespaces=())

    name: str
    version: str
    step_s: float
    obs_steps: int
    pred_steps: int


class WarningOut(BaseModel):
    """Something implausible about the agent's input, answered all the same."""

    type: Literal["fast_agent", "pixel_like_scene"]
    msg: str


class ModeOut(BaseModel):
    """One of an agent's K weighted modes: a trajectory and its per-step 2-D Gaussians."""

    probability: float = Field(description="The mode's probability; an agent's modes sum to 1 "
                                           "and come most probable first.")
    positions: list[tuple[float, float]] = Field(description="pred_steps points, metres.")
    covariance: list[tuple[float, float, float]] = Field(description=(
        "Per step, the mode's 2-D Gaussian as (sxx, sxy, syy) in m^2 (calibrated on the "
        "model's validation files)."))


class AgentOut(BaseModel):
    """Prediction for one agent, in the order sent."""

    id: str | int = Field(description="The agent's id exactly as sent (string or integer).")
    positions: list[tuple[float, float]] = Field(description="pred_steps points, metres, "
                                                             "first one step after 'now'.")
    confidence: list[float] | None = Field(None, description=(
        "Absent when the request's outputs leave it out. Per step, in [0, 1]. Models with "
        "uncertainty (a 'covariance'): the probability that "
        "the agent is within 0.5 m of the returned position, from the calibrated covariance. "
        "Field models: the association field's value; 0 where extrapolated."))
    covariance: list[tuple[float, float, float]] | None = Field(None, description=(
        "Per step, the 2-D Gaussian of the position as (sxx, sxy, syy) in m^2, calibrated on "
        "the model's validation files (fallbacks: the calibrated constant-velocity one); null "
        "for models without uncertainty; absent when the request's outputs leave it out."))
    modes: list[ModeOut] | None = Field(None, description=(
        "Only when the request asked for modes (\"modes\": K): K weighted modes, most "
        "probable first, probabilities summing to 1. positions stays the single best "
        "estimate; covariance is then the mixture's second moment about positions and "
        "confidence its probability within 0.5 m. Fallback agents get K modes of the "
        "calibrated constant-velocity scale mixture (same positions, the covariance times "
        "fitted factors)."))
    source: Literal["model", "fallback"]
    reason: str | None = Field(None, description="Why the fallback was used.")
    warnings: list[WarningOut] | None = Field(None, description=(
        "Present only when the input looks implausible but was answered as sent: an agent "
        "faster than anyone on foot (fast_agent), a scene whose tracks look like pixels "
        "(pixel_like_scene). Absent otherwise."))


class SceneTiming(BaseModel):
    rasterise: float
    forward: float
    decode: float
    total: float


class RequestTiming(BaseModel):
    queue: float
    rasterise: float
    forward: float
    decode: float
    total: float


class SceneOut(BaseModel):
    scene_id: str | None
    agents: list[AgentOut]
    windows: int = Field(description="Raster windows used for the scene.")
    timing_ms: SceneTiming


class PredictResponse(BaseModel):
    """Body of a 200 from ``POST /predict``."""

    model_config = ConfigDict(protected_namespaces=())

    model: ModelRef
    scenes: list[SceneOut]
    agent_count: int
    timing_ms: RequestTiming


class ValidationErrorItem(BaseModel):
    """One problem of a 422: where (``loc``, from ``body`` down to the field) and why."""

    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """Body of a 422 (FastAPI's format)."""

    detail: list[ValidationErrorItem]


class ErrorBody(BaseModel):
    """Body of non-422 errors."""

    detail: str
