"""Protobuf <-> :mod:`app.oip`: requests decoded through :func:`app.oip.request_from_parts`
(the same checks and messages as the HTTP body), outputs always as ``raw_output_contents``."""

from __future__ import annotations

from typing import Any

import numpy as np
from tritonclient.grpc import service_pb2 as pb

from app.oip import DATATYPES, InferRequest, OIPError, OutputTensor, request_from_parts

# InferTensorContents field per datatype (the typed alternative to raw_input_contents)
_CONTENTS = {"BOOL": "bool_contents", "INT8": "int_contents", "INT16": "int_contents",
             "INT32": "int_contents", "INT64": "int64_contents", "UINT8": "uint_contents",
             "UINT16": "uint_contents", "UINT32": "uint_contents", "UINT64": "uint64_contents",
             "FP32": "fp32_contents", "FP64": "fp64_contents"}


def parameter_value(p: Any) -> Any:
    """The Python value of an ``InferParameter`` (its one set field), None when unset."""
    which = p.WhichOneof("parameter_choice")
    return None if which is None else getattr(p, which)


def _params(m: Any) -> dict[str, Any]:
    return {k: parameter_value(v) for k, v in m.items()}


def decode_request(req: Any) -> InferRequest:
    """A ``ModelInferRequest`` as the protocol's request: inputs from ``raw_input_contents``
    (one per input, in order) or from each input's typed ``contents``.

    Raises:
        OIPError: what the HTTP body's decoder says of the same tensors, or a count of
            ``raw_input_contents`` that does not match the inputs.
    """
    raw = list(req.raw_input_contents)
    if raw and len(raw) != len(req.inputs):
        raise OIPError(f"raw_input_contents has {len(raw)} entries but the request has "
                       f"{len(req.inputs)} inputs; send one per input, in order, or none")
    specs: list[dict[str, Any]] = []
    for i, t in enumerate(req.inputs):
        spec: dict[str, Any] = {"name": t.name, "datatype": t.datatype, "shape": list(t.shape),
                                "parameters": _params(t.parameters)}
        if raw:
            spec["parameters"]["binary_data_size"] = len(raw[i])
        else:
            field = _CONTENTS.get(t.datatype)
            if field is None and t.datatype not in DATATYPES:
                field = "fp32_contents"  # the decoder names the bad datatype
            spec["data"] = list(getattr(t.contents, field)) if field else []
        specs.append(spec)
    outputs = [{"name": o.name, "parameters": _params(o.parameters)} for o in req.outputs]
    head: dict[str, Any] = {"inputs": specs, "parameters": _params(req.parameters)}
    if req.id:
        head["id"] = req.id
    if outputs:
        head["outputs"] = outputs
    return request_from_parts(head, memoryview(b"".join(raw)))


def encode_response(model_name: str, version: str, request_id: str | None,
                    outputs: list[OutputTensor]) -> Any:
    """A ``ModelInferResponse`` with every output as ``raw_output_contents`` (little-endian,
    BOOL as one byte each), in the order of ``outputs``."""
    res = pb.ModelInferResponse(model_name=model_name, model_version=version,
                                id=request_id or "")
    for o in outputs:
        arr = np.ascontiguousarray(o.array, dtype=DATATYPES[o.datatype])
        res.outputs.add(name=o.name, datatype=o.datatype, shape=list(arr.shape))
        res.raw_output_contents.append(
            (arr.astype(np.uint8) if o.datatype == "BOOL" else arr).tobytes())
    return res
