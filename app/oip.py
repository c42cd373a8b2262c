"""Open Inference Protocol (KServe v2 / Triton HTTP) codec: inference requests to numpy tensors
and numpy tensors to inference responses, JSON tensors and the binary tensor data extension.

Pure functions over bytes (numpy and orjson; no web framework): the route in
:mod:`app.routers.v2` passes the body and the ``Inference-Header-Content-Length`` header in and
sends what :func:`encode_infer_response` returns.

Binary tensor data (Triton's ``binary_tensor_data`` extension): when the request carries the
``Inference-Header-Content-Length`` header, its first that many bytes are the JSON inference
header and the rest are the inputs' raw tensors, one after the other in the order of the inputs
that declare ``parameters.binary_data_size`` (their byte counts), little-endian, row-major;
``BOOL`` is one byte per element. An output is sent the same way when its
``parameters.binary_data`` is true, or, for outputs that do not say, when the request's
``parameters.binary_data_output`` is true; the response then carries the same header and is
``application/octet-stream``.

Every problem raises :class:`OIPError`, whose message names the field and the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

HEADER_LENGTH = "Inference-Header-Content-Length"
JSON_TYPE = "application/json"
BINARY_TYPE = "application/octet-stream"

# Triton datatypes this codec (de)serialises, as little-endian numpy dtypes (BYTES is not).
DATATYPES: dict[str, np.dtype] = {
    "BOOL": np.dtype(np.bool_),
    "UINT8": np.dtype("<u1"), "UINT16": np.dtype("<u2"), "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"),
    "INT8": np.dtype("<i1"), "INT16": np.dtype("<i2"), "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"),
    "FP16": np.dtype("<f2"), "FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"),
}
_JSON_KINDS = {"b": "b", "u": "iu", "i": "iu", "f": "iuf"}  # dtype kind -> accepted JSON kinds


class OIPError(ValueError):
    """A request the protocol cannot serve: answered ``{"error": message}`` with ``status``."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.message = message
        self.status = status


@dataclass
class RequestedOutput:
    """One entry of the request's ``outputs``: the name and its ``binary_data`` flag (None
    when the entry does not say)."""

    name: str
    binary: bool | None = None


@dataclass
class InferRequest:
    """A decoded inference request.

    Attributes:
        inputs: name -> ``(datatype, array)``, the array in the input's ``shape`` (read-only
            when it came as binary data).
        outputs: the requested outputs in order, or None (the model's default set).
        parameters: the request-level ``parameters`` (``binary_data_output`` included).
    """

    id: str | None
    inputs: dict[str, tuple[str, np.ndarray]]
    outputs: list[RequestedOutput] | None
    parameters: dict[str, Any] = field(default_factory=dict)

    @property
    def binary_output(self) -> bool:
        """The request-level ``binary_data_output`` flag (default False)."""
        return bool(self.parameters.get("binary_data_output", False))


@dataclass
class OutputTensor:
    """One tensor of a response: ``array`` is cast to ``datatype``; ``binary`` chooses the
    binary tensor data extension over a JSON ``data`` list."""

    name: str
    datatype: str
    array: np.ndarray
    binary: bool = False


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, memoryview]:
    if header_length is None:
        return body, memoryview(b"")
    try:
        n = int(header_length)
    except ValueError:
        raise OIPError(f"{HEADER_LENGTH} header {header_length!r} is not an integer") from None
    if not 0 < n <= len(body):
        raise OIPError(f"{HEADER_LENGTH} header is {n} but the body has {len(body)} bytes")
    return body[:n], memoryview(body)[n:]


def _load_header(raw: bytes) -> dict[str, Any]:
    try:
        head = orjson.loads(raw)
    except orjson.JSONDecodeError as e:
        hint = (" (JSON cannot carry NaN: mark unobserved steps with the 'valid' input, or send "
                "the tensors as binary data)") if b"NaN" in raw else ""
        raise OIPError(f"the inference header is not valid JSON: {e}{hint}") from None
    if not isinstance(head, dict):
        raise OIPError("the inference header must be a JSON object")
    return head


def _params(obj: dict[str, Any], where: str) -> dict[str, Any]:
    p = obj.get("parameters", {})
    if not isinstance(p, dict):
        raise OIPError(f"{where}.parameters must be an object")
    return p


def _shape(spec: dict[str, Any], where: str) -> tuple[int, ...]:
    shape = spec.get("shape")
    if not isinstance(shape, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise OIPError(f"{where}.shape must be a list of non-negative integers, not {shape!r}")
    return tuple(shape)


def _json_data(data: Any, datatype: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    dtype = DATATYPES[datatype]
    count = math.prod(shape)
    if not isinstance(data, list):
        raise OIPError(f"{where}.data must be a list (row-major, flat or nested)")
    try:
        arr = np.asarray(data)
    except ValueError:
        raise OIPError(f"{where}.data is a ragged nested list") from None
    if arr.size != count:
        raise OIPError(f"{where}.data has {arr.size} elements but shape {list(shape)} needs "
                       f"{count}")
    if count and arr.dtype.kind not in _JSON_KINDS[dtype.kind]:
        want = "true/false" if datatype == "BOOL" else "numbers"
        raise OIPError(f"{where}.data must hold {want} for datatype {datatype}")
    with np.errstate(over="ignore", invalid="ignore"):
        return arr.astype(dtype).reshape(shape)


def _binary_data(buf: memoryview, datatype: str, shape: tuple[int, ...], where: str
                 ) -> np.ndarray:
    dtype = DATATYPES[datatype]
    want = math.prod(shape) * dtype.itemsize
    if len(buf) != want:
        raise OIPError(f"{where}.parameters.binary_data_size is {len(buf)} bytes but shape "
                       f"{list(shape)} of {datatype} needs {want}")
    if datatype == "BOOL":
        return (np.frombuffer(buf, dtype=np.uint8) != 0).reshape(shape)
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _decode_inputs(specs: Any, binary: memoryview) -> dict[str, tuple[str, np.ndarray]]:
    if not isinstance(specs, list) or not specs:
        raise OIPError("inputs must be a non-empty list of tensors")
    out: dict[str, tuple[str, np.ndarray]] = {}
    offset = 0
    for i, spec in enumerate(specs):
        where = f"inputs[{i}]"
        if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
            raise OIPError(f"{where} must be an object with a string 'name'")
        name = spec["name"]
        where = f"inputs[{i}] ({name!r})"
        if name in out:
            raise OIPError(f"{where}: input {name!r} appears more than once")
        datatype = spec.get("datatype")
        if datatype not in DATATYPES:
            raise OIPError(f"{where}.datatype {datatype!r} is not supported "
                           f"(one of {', '.join(DATATYPES)})")
        shape = _shape(spec, where)
        size = _params(spec, where).get("binary_data_size")
        if size is not None:
            if "data" in spec:
                raise OIPError(f"{where} has both data and parameters.binary_data_size")
            if not isinstance(size, int) or isinstance(size, bool) or size < 0:
                raise OIPError(f"{where}.parameters.binary_data_size must be a non-negative "
                               "integer")
            if offset + size > len(binary):
                raise OIPError(f"{where}.parameters.binary_data_size ({size}) runs past the "
                               f"{len(binary)} bytes of binary data after the inference header"
                               + ("" if len(binary) else f" (is the {HEADER_LENGTH} header "
                                                         "missing?)"))
            arr = _binary_data(binary[offset:offset + size], datatype, shape, where)
            offset += size
        elif "data" in spec:
            arr = _json_data(spec["data"], datatype, shape, where)
        else:
            raise OIPError(f"{where} has neither data nor parameters.binary_data_size")
        out[name] = (datatype, arr)
    if offset != len(binary):
        raise OIPError(f"the body has {len(binary)} bytes after the inference header but the "
                       f"inputs' binary_data_size add up to {offset}")
    return out


def _decode_outputs(specs: Any) -> list[RequestedOutput] | None:
    if specs is None:
        return None
    if not isinstance(specs, list):
        raise OIPError("outputs must be a list")
    outs: list[RequestedOutput] = []
    for i, spec in enumerate(specs):
        if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
            raise OIPError(f"outputs[{i}] must be an object with a string 'name'")
        where = f"outputs[{i}] ({spec['name']!r})"
        params = _params(spec, where)
        if params.get("classification"):
            raise OIPError(f"{where}.parameters.classification is not supported")
        binary = params.get("binary_data")
        if binary is not None and not isinstance(binary, bool):
            raise OIPError(f"{where}.parameters.binary_data must be true or false")
        if any(o.name == spec["name"] for o in outs):
            raise OIPError(f"{where}: output {spec['name']!r} is requested more than once")
        outs.append(RequestedOutput(spec["name"], binary))
    return outs


def parse_infer_request(body: bytes, header_length: str | None = None) -> InferRequest:
    """Decode ``POST /v2/models/{name}/infer``.

    Args:
        body: the request body (JSON inference header, then binary tensors if any).
        header_length: the ``Inference-Header-Content-Length`` header, or None (the whole
            body is the JSON header).

    Raises:
        OIPError: malformed header, unknown datatype, shape/data/size mismatch.
    """
    raw, binary = _split_body(body, header_length)
    return request_from_parts(_load_header(raw), binary)


def request_from_parts(head: dict[str, Any], binary: memoryview) -> InferRequest:
    """An inference request from its JSON header (as a dict) and the binary tensor data that
    its inputs' ``parameters.binary_data_size`` point into, in order: what every front end
    (the HTTP body, gRPC's ``raw_input_contents``) decodes through.

    Raises:
        OIPError: as :func:`parse_infer_request`.
    """
    rid = head.get("id")
    if rid is not None and not isinstance(rid, str):
        raise OIPError("id must be a string")
    params = _params(head, "request")
    bdo = params.get("binary_data_output")
    if bdo is not None and not isinstance(bdo, bool):
        raise OIPError("parameters.binary_data_output must be true or false")
    return InferRequest(rid, _decode_inputs(head.get("inputs"), binary),
                        _decode_outputs(head.get("outputs")), params)


def encode_infer_response(model_name: str, model_version: str, request_id: str | None,
                          outputs: list[OutputTensor]) -> tuple[bytes, int | None]:
    """The body of an inference response and, when any output is binary, the length of its
    JSON header (the ``Inference-Header-Content-Length`` to send; None: all JSON).

    JSON outputs carry ``data`` as a flat row-major list (float32 values written in their
    shortest float32 form); binary ones ``parameters.binary_data_size`` and their bytes after
    the header, in the order of ``outputs``.
    """
    specs: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for o in outputs:
        arr = np.ascontiguousarray(o.array, dtype=DATATYPES[o.datatype])
        spec: dict[str, Any] = {"name": o.name, "datatype": o.datatype,
                                "shape": list(arr.shape)}
        if o.binary:
            blob = (arr.astype(np.uint8) if o.datatype == "BOOL" else arr).tobytes()
            spec["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            spec["data"] = arr.ravel()
        specs.append(spec)
    head: dict[str, Any] = {"model_name": model_name, "model_version": model_version}
    if request_id is not None:
        head["id"] = request_id
    head["outputs"] = specs
    raw = orjson.dumps(head, option=orjson.OPT_SERIALIZE_NUMPY)
    if not blobs:
        return raw, None
    return b"".join([raw, *blobs]), len(raw)
