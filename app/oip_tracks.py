"""The served models' tensor signature on the Open Inference Protocol: metadata, the checks that
turn the ``positions`` / ``valid`` / ``timestamps`` inputs into the agents' histories on the model
grid (the same :class:`app.tiling.Histories` ``POST /predict`` plans from), and the output tensors
of a :class:`app.pipeline.SceneAnswer`.

One request is one scene; agent ``i`` is row ``i`` (its id, for the merged answer, is ``"i"``).

Row ``i`` of ``positions`` ``[N, T, 2]`` (metres, oldest step first, ``T <= obs_steps``) is the
``POST /predict`` agent whose ``positions`` are the row's observed steps (``valid`` true, or not
NaN when there is no ``valid``), in order, so its last observed step is its "now":

* with ``timestamps`` ``[N, T]`` (seconds, strictly increasing over the observed steps) those
  are the agent's ``timestamps``;
* without, the steps are one model step apart: an agent whose observed steps are contiguous is
  sent without timestamps, one with a gap inside them with the times ``j * step_s`` of its
  observed columns ``j`` (so the gap is interpolated as ``/predict`` does for timestamps).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.oip import OIPError, OutputTensor, RequestedOutput
from app.pipeline import SceneAnswer
from app.schemas import MAX_ABS_COORD_M, MAX_ABS_TIME_S
from app.store import ServedModel
from app.tiling import Histories, resample_flat

POSITIONS, VALID, TIMESTAMPS = "positions", "valid", "timestamps"
INPUT_TYPES = {POSITIONS: "FP32", VALID: "BOOL", TIMESTAMPS: "FP64"}
OUTPUTS = ("positions", "confidence", "fallback", "covariance")
MODE_OUTPUTS = ("mode_probability", "mode_positions", "mode_covariance")
OUTPUT_TYPES = {"positions": "FP32", "confidence": "FP32", "fallback": "BOOL",
                "covariance": "FP32", "mode_probability": "FP32", "mode_positions": "FP32",
                "mode_covariance": "FP32"}
PLATFORM = "ssp-serve"


def output_names(model: ServedModel, modes: bool = False) -> list[str]:
    """The model's outputs: ``covariance`` only for models with a calibration; the ``mode_*``
    outputs only for models with modes, and (``modes``) for a request that asked for them."""
    names = [o for o in OUTPUTS if o != "covariance" or model.predictor.calibration]
    return names + list(MODE_OUTPUTS) if modes and model.predictor.max_modes else names


def model_metadata(model: ServedModel) -> dict[str, Any]:
    """``GET /v2/models/{name}``: the inputs and outputs, -1 for the agent dimension."""
    p = model.predictor
    t, k = p.obs_steps, p.pred_steps
    out_shapes = {"positions": [-1, k, 2], "confidence": [-1, k], "fallback": [-1],
                  "covariance": [-1, k, 3], "mode_probability": [-1, -1],
                  "mode_positions": [-1, -1, k, 2], "mode_covariance": [-1, -1, k, 3]}
    return {
        "name": model.name, "versions": [p.version], "platform": PLATFORM,
        "inputs": [{"name": POSITIONS, "datatype": "FP32", "shape": [-1, t, 2]},
                   {"name": VALID, "datatype": "BOOL", "shape": [-1, t]},
                   {"name": TIMESTAMPS, "datatype": "FP64", "shape": [-1, t]}],
        "outputs": [{"name": o, "datatype": OUTPUT_TYPES[o], "shape": out_shapes[o]}
                    for o in output_names(model, modes=True)],
    }


def _first(mask: np.ndarray) -> str:
    """``[i, j]`` (or ``[i]``) of the first true element, for error messages."""
    return str([int(x) for x in np.argwhere(mask)[0]])


def _positions(inputs: dict[str, tuple[str, np.ndarray]], obs_steps: int, max_agents: int
               ) -> np.ndarray:
    for name, (datatype, _) in inputs.items():
        if name not in INPUT_TYPES:
            raise OIPError(f"unknown input {name!r}; the inputs are {', '.join(INPUT_TYPES)}")
        if datatype != INPUT_TYPES[name]:
            raise OIPError(f"input {name!r} has datatype {datatype}; expected "
                           f"{INPUT_TYPES[name]}")
    if POSITIONS not in inputs:
        raise OIPError(f"input {POSITIONS!r} (FP32 [N, T, 2]) is required")
    pos = inputs[POSITIONS][1]
    if pos.ndim != 3 or pos.shape[2] != 2 or not 1 <= pos.shape[1] <= obs_steps:
        raise OIPError(f"input 'positions' has shape {list(pos.shape)}; expected [N, T, 2] "
                       f"with 1 <= T <= {obs_steps}")
    if not 1 <= pos.shape[0] <= max_agents:
        raise OIPError(f"input 'positions' has {pos.shape[0]} agents; 1 to {max_agents} "
                       "per request")
    for name in (VALID, TIMESTAMPS):
        if name in inputs and inputs[name][1].shape != pos.shape[:2]:
            raise OIPError(f"input {name!r} has shape {list(inputs[name][1].shape)}; expected "
                           f"{list(pos.shape[:2])} (that of positions without the last axis)")
    return pos


def _observed(pos: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    if valid is None:
        nan = np.isnan(pos)
        if (nan[..., 0] != nan[..., 1]).any():
            raise OIPError(f"input 'positions': step {_first(nan[..., 0] != nan[..., 1])} has "
                           "one coordinate NaN and the other not")
        observed = ~nan[..., 0]
    else:
        observed = np.asarray(valid, dtype=bool)
        fin = np.isfinite(pos)
        bad = observed & ~(fin[..., 0] & fin[..., 1])
        if bad.any():
            raise OIPError(f"input 'positions': step {_first(bad)} is not finite but 'valid' "
                           "is true there")
    every = bool(observed.all())
    pts = pos if every else pos[observed]
    if not np.isfinite(pts).all() or (np.abs(pts) > MAX_ABS_COORD_M).any():
        bad = observed & ~(np.isfinite(pos) & (np.abs(pos) <= MAX_ABS_COORD_M)).all(-1)
        raise OIPError(f"input 'positions': step {_first(bad)} is infinite or beyond "
                       f"+-{MAX_ABS_COORD_M:g} m")
    empty = np.zeros(len(observed), bool) if every else ~observed.any(1)
    if empty.any():
        raise OIPError(f"input 'positions': agent {_first(empty)} has no observed step (at "
                       "least one is needed)")
    return observed


def _timestamps(ts: np.ndarray, observed: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    t = ts[observed]
    if not np.isfinite(t).all() or (np.abs(t) > MAX_ABS_TIME_S).any():
        bad = observed & ~(np.isfinite(ts) & (np.abs(ts) <= MAX_ABS_TIME_S))
        raise OIPError(f"input 'timestamps': {_first(bad)} is not finite or beyond "
                       f"+-{MAX_ABS_TIME_S:g} s at an observed step")
    owner = np.repeat(np.arange(len(lengths)), lengths)
    bad = (owner[1:] == owner[:-1]) & ~(np.diff(t) > 0)
    if bad.any():
        agent = int(owner[1:][bad][0])
        raise OIPError(f"input 'timestamps': agent [{agent}] is not strictly increasing over "
                       "its observed steps")
    return t


def histories(inputs: dict[str, tuple[str, np.ndarray]], obs_steps: int, step_s: float,
              max_agents: int) -> Histories:
    """The agents' :class:`Histories` on the model grid from the decoded inputs (see the module
    docstring).

    Args:
        inputs: name -> ``(datatype, array)``: ``positions`` FP32 ``[N, T, 2]`` metres,
            optional ``valid`` BOOL ``[N, T]``, optional ``timestamps`` FP64 ``[N, T]`` s.
        obs_steps, step_s: the model's grid (8 steps of 0.4 s).
        max_agents: agents per request (``SSP_MAX_AGENTS_PER_SCENE``).

    Raises:
        OIPError: unknown input, wrong datatype or shape, a row with no observed step, a
            non-finite or absurd coordinate or time, non-increasing timestamps.
    """
    pos = _positions(inputs, obs_steps, max_agents)
    valid = inputs[VALID][1] if VALID in inputs else None
    observed = _observed(pos, valid)
    n, t_steps = observed.shape
    every = bool(observed.all())  # the usual request: no step missing, no copy by mask
    lengths = np.full(n, t_steps, np.int64) if every else observed.sum(1)
    flat = (pos.reshape(-1, 2) if every else pos[observed]).astype(np.float64)
    if TIMESTAMPS in inputs:
        times = _timestamps(inputs[TIMESTAMPS][1], observed, lengths)
        has_t = np.ones(len(pos), bool)
    elif every:
        times = np.tile(np.arange(t_steps), n) * step_s
        has_t = np.zeros(n, bool)
    else:
        cols = np.nonzero(observed)[1]
        times = cols * step_s
        first = np.argmax(observed, 1)
        last = observed.shape[1] - 1 - np.argmax(observed[:, ::-1], 1)
        has_t = last - first + 1 != lengths  # a gap inside the observed steps
    return resample_flat(flat, lengths, has_t, times, step_s, obs_steps)


_ROW_IDS: list[str] = []


def row_ids(n: int) -> list[str]:
    """The ids ``"0" .. "n-1"`` of a request's rows (a new list; the strings are made once)."""
    if len(_ROW_IDS) < n:
        _ROW_IDS.extend(map(str, range(len(_ROW_IDS), n)))
    return _ROW_IDS[:n]


def check_outputs(model: ServedModel, requested: list[RequestedOutput] | None,
                  modes: bool = False) -> list[RequestedOutput]:
    """The outputs to send: ``requested``, or all of :func:`output_names` when None (with
    ``modes``, the ``mode_*`` ones too).

    Raises:
        OIPError: an output the model does not have, or a ``mode_*`` output without the
            ``modes`` parameter.
    """
    names = output_names(model, modes)
    if requested is None:
        return [RequestedOutput(n) for n in names]
    for r in requested:
        if r.name in MODE_OUTPUTS and model.predictor.max_modes and not modes:
            raise OIPError(f"output {r.name!r} needs the request parameter 'modes' (K, 1 to "
                           f"{model.predictor.max_modes})")
        if r.name not in names:
            raise OIPError(f"unknown output {r.name!r}; model {model.name!r} has "
                           f"{', '.join(names)}")
    return requested


def output_tensors(model: ServedModel, ans: SceneAnswer,
                   requested: list[RequestedOutput] | None, binary_default: bool
                   ) -> list[OutputTensor]:
    """The requested outputs (all of :func:`output_names` when None) of one scene's answer:
    ``positions`` FP32 ``[N, pred_steps, 2]`` m, ``confidence`` FP32 ``[N, pred_steps]``,
    ``fallback`` BOOL ``[N]``, ``covariance`` FP32 ``[N, pred_steps, 3]`` m^2 (xx, xy, yy);
    with modes, ``mode_probability`` FP32 ``[N, K]``, ``mode_positions`` FP32 ``[N, K,
    pred_steps, 2]``, ``mode_covariance`` FP32 ``[N, K, pred_steps, 3]``.

    Raises:
        OIPError: an output the model does not have.
    """
    arrays = {"positions": ans.positions, "confidence": ans.confidence,
              "fallback": ans.fallback, "covariance": ans.covariance}
    if ans.modes is not None:
        arrays.update({"mode_probability": ans.modes.probability,
                       "mode_positions": ans.modes.positions_m,
                       "mode_covariance": ans.modes.covariance_m2})
    out = []
    for r in check_outputs(model, requested, ans.modes is not None):
        binary = binary_default if r.binary is None else r.binary
        out.append(OutputTensor(r.name, OUTPUT_TYPES[r.name], arrays[r.name], binary))
    return out
