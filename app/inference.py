"""The Open Inference Protocol's core, shared by its front ends (HTTP ``/v2``, gRPC): a decoded
:class:`app.oip.InferRequest` -> the request plan (parameters, histories, windows), and the
batcher's result -> the output tensors. The front ends only decode and encode their wire format
and map errors to their status codes; the plan, the batcher and the merge are the same as
``POST /predict``'s.
"""

from __future__ import annotations

from typing import Any

from app import oip_tracks
from app.batching import JobResult
from app.limits import MAX_MODES
from app.oip import InferRequest, OIPError, OutputTensor
from app.pipeline import PlanError, RequestPlan, ScenePlan, merge_request, plan_scenes
from app.settings import Settings
from app.store import ModelRegistry, SceneNotFound, SceneStore, ServedModel
from ssp.contracts.predictor import ALL_OUTPUTS

SERVER_NAME = "ssp-serve"  # the protocol's server metadata, on every front end
EXTENSIONS = ["binary_tensor_data", "parameters"]
# request-level parameters understood here (binary_data_output is the codec's)
PARAMETERS = ("scene_id", "binary_data_output", "timeout", "priority", "modes")


def served_model(registry: ModelRegistry, name: str, version: str | None) -> ServedModel:
    """The served model (ModelNotFound -> 404, NotReady -> 503); 404 for another version."""
    model = registry.get(name)
    if version is not None and version != model.predictor.version:
        raise OIPError(f"model {name!r} has no version {version!r}; served: "
                       f"{model.predictor.version!r}", status=404)
    return model


def request_parameters(req: InferRequest, scenes: SceneStore, settings: Settings
                       ) -> tuple[Any, float]:
    """The scene bundle named by ``scene_id`` (or None) and the timeout in seconds."""
    unknown = sorted(set(req.parameters) - set(PARAMETERS))
    if unknown:
        raise OIPError(f"parameters: unknown request parameter {unknown[0]!r} (known: "
                       f"{', '.join(PARAMETERS)})")
    scene_id = req.parameters.get("scene_id")
    bundle = None
    if scene_id is not None:
        if not isinstance(scene_id, str):
            raise OIPError("parameters.scene_id must be a string")
        try:
            bundle = scenes.get(scene_id)
        except SceneNotFound:
            raise OIPError(f"parameters.scene_id: unknown scene {scene_id!r}; known: "
                           f"{sorted(scenes.scenes)}") from None
    timeout_s = settings.request_timeout_s
    t_us = req.parameters.get("timeout")
    if t_us is not None:  # Triton's request timeout, microseconds
        if not isinstance(t_us, int) or isinstance(t_us, bool) or t_us <= 0:
            raise OIPError("parameters.timeout must be a positive integer (microseconds)")
        timeout_s = min(timeout_s, t_us / 1e6)
    return bundle, timeout_s


def request_modes(req: InferRequest) -> int | None:
    """The ``modes`` request parameter (K), or None.

    Raises:
        OIPError: not an integer from 1 to :data:`app.limits.MAX_MODES`.
    """
    k = req.parameters.get("modes")
    if k is not None and (not isinstance(k, int) or isinstance(k, bool)
                          or not 1 <= k <= MAX_MODES):
        raise OIPError(f"parameters.modes must be an integer from 1 to {MAX_MODES}, got {k!r}")
    return k


def plan_infer(req: InferRequest, model: ServedModel, scenes: SceneStore, settings: Settings
               ) -> tuple[RequestPlan, float]:
    """Check the request's outputs and parameters and plan its one scene: ``(plan, timeout
    in seconds)``.

    Raises:
        OIPError: an unknown output or parameter, bad tensors, an unknown scene, a plan the
            service refuses (too fast, too many windows), naming the input or parameter.
    """
    bundle, timeout_s = request_parameters(req, scenes, settings)
    modes = request_modes(req)
    oip_tracks.check_outputs(model, req.outputs, bool(modes))
    pred = model.predictor
    hist = oip_tracks.histories(req.inputs, pred.obs_steps, pred.step_s,
                                settings.max_agents_per_scene)
    sp = ScenePlan(bundle.scene_id if bundle else None, oip_tracks.row_ids(len(hist.tracks_m)),
                   hist)
    try:
        plan = plan_scenes([sp], model, [bundle], settings, modes,
                           outputs=_computed_outputs(req))
    except PlanError as e:
        field = {"scene_id": "parameters.scene_id", "modes": "parameters.modes"}.get(
            str(e.errors[0]["loc"][-1]), "input 'positions'")
        raise OIPError(f"{field}: {e}") from None
    return plan, timeout_s


def _computed_outputs(req: InferRequest) -> frozenset[str]:
    """What the predictor computes for the request's outputs: positions always (the fallback
    flags need them), confidence and covariance when asked for (all when none are named)."""
    if req.outputs is None:
        return ALL_OUTPUTS
    return frozenset({"positions"} | {r.name for r in req.outputs} & ALL_OUTPUTS)


def infer_outputs(req: InferRequest, plan: RequestPlan, result: JobResult, model: ServedModel
                  ) -> list[OutputTensor]:
    """The requested output tensors of a planned request's result (fallbacks merged)."""
    (ans,) = merge_request(plan, result, model)
    return oip_tracks.output_tensors(model, ans, req.outputs, req.binary_output)

