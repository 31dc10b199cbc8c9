"""Tensors of a v2 inference request and response: JSON ``data`` and Triton's binary tensor data extension.

The extension, as tritonclient uses it by default: the body is the JSON header followed by the raw
tensors, the header's length is in the ``Inference-Header-Content-Length`` request header, and each
binary input says its byte count in ``parameters.binary_data_size``; its bytes follow the header in
the order of the inputs, little-endian, row-major. Outputs come back the same way when the request
asks for them binary (``binary_data_output`` for all, or ``binary_data`` per output), with the
response's header length in the same response header.

Everything a client can get wrong is a 422 (``validation_error``, or ``invalid_observation`` for
the observation's shape, as /v1 answers a wrong-length observation) that names the tensor and what
was expected; nothing here raises anything else at a client's bytes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np

from serving.errors import ApiError, ErrorCode
from serving.v2_schemas import InferInput, TensorSpec

HEADER_LENGTH = "inference-header-content-length"

# datatype -> (numpy little-endian dtype, bytes per element, JSON element check, what the element must be)
_DTYPES: dict[str, tuple[str, int, type | tuple[type, ...], str]] = {
    "FP64": ("<f8", 8, (int, float), "a JSON number"),
    "FP32": ("<f4", 4, (int, float), "a JSON number"),
    "INT64": ("<i8", 8, int, "a JSON integer"),
}


def _bad(message: str, code: ErrorCode = ErrorCode.validation_error) -> ApiError:
    return ApiError(code, message)


def split_body(body: bytes, header_length: str | None) -> tuple[bytes, memoryview]:
    """The JSON header and the binary part after it (empty without the extension)."""
    if header_length is None:
        return body, memoryview(b"")
    try:
        n = int(header_length)
    except ValueError:
        raise _bad(f"Inference-Header-Content-Length must be an integer, got {header_length[:40]!r}") from None
    if not 0 < n <= len(body):
        raise _bad(f"Inference-Header-Content-Length {n} is outside the body's {len(body)} bytes")
    return body[:n], memoryview(body)[n:]


def _flatten(data: list[Any], shape: tuple[int, ...]) -> list[Any]:
    """``data`` row-major and flat: given flat, or nested exactly as ``shape`` (both allowed by the protocol)."""
    if not any(isinstance(x, list) for x in data):
        return data
    out: list[Any] = []

    def walk(node: Any, depth: int) -> None:
        if depth == len(shape):
            if isinstance(node, list):
                raise ValueError
            out.append(node)
            return
        if not isinstance(node, list) or len(node) != shape[depth]:
            raise ValueError
        for x in node:
            walk(x, depth + 1)

    try:
        walk(data, 0)
    except ValueError:
        raise _bad(f"data nested as neither a flat list nor the shape {list(shape)}") from None
    return out


def decode_input(inp: InferInput, spec: TensorSpec, model: str, binary: memoryview, offset: int) -> tuple[list[Any], int]:
    """The input's values as Python numbers (row-major) and the offset of the next binary input.

    Checked against the model's signature: the datatype exactly (no FP32 for FP64, as /v1 takes no
    string for a number), the shape exactly, the byte count of binary data, and for JSON data each
    element's JSON type. Values themselves (finite, in bounds) are the episode service's to check,
    with the same messages as /v1.
    """
    where = f"input {inp.name!r}"
    if inp.datatype != spec.datatype:
        raise _bad(f"{where} has datatype {inp.datatype!r}; model {model!r} takes {spec.datatype} (GET /v2/models/{model})")
    if tuple(inp.shape) != spec.shape:
        code = ErrorCode.invalid_observation if spec.name == "observation" else ErrorCode.validation_error
        raise _bad(f"{where} has shape {inp.shape}; model {model!r} takes {list(spec.shape)} (GET /v2/models/{model})", code)
    np_dtype, itemsize, json_types, json_what = _DTYPES[spec.datatype]
    count = math.prod(spec.shape)
    params = inp.parameters or {}
    for key in params:
        if key != "binary_data_size":
            hint = " (shared memory is not supported)" if key.startswith("shared_memory") else ""
            raise _bad(f"{where}: unknown parameter {key!r}{hint}; inputs take only binary_data_size")
    size = params.get("binary_data_size")
    if size is not None:
        if inp.data is not None:
            raise _bad(f"{where} has both data and binary_data_size; send one")
        if isinstance(size, bool) or not isinstance(size, int):
            raise _bad(f"{where}: binary_data_size must be an integer")
        want = count * itemsize
        if size != want:
            raise _bad(f"{where}: binary_data_size {size} is not the {want} bytes of {count} {spec.datatype} values")
        if offset + size > len(binary):
            raise _bad(f"{where}: its {size} binary bytes run past the end of the body "
                       f"({len(binary) - offset} left after the JSON header and the binary inputs before it)")
        values = np.frombuffer(binary[offset:offset + size], np_dtype).tolist()
        return values, offset + size
    if inp.data is None:
        raise _bad(f"{where} has neither data nor parameters.binary_data_size")
    flat = _flatten(inp.data, spec.shape)
    if len(flat) != count:
        code = ErrorCode.invalid_observation if spec.name == "observation" else ErrorCode.validation_error
        raise _bad(f"{where} has {len(flat)} values for shape {list(spec.shape)}", code)
    for i, x in enumerate(flat):
        if isinstance(x, bool) or not isinstance(x, json_types):  # bool is an int in Python, not in JSON
            shown = json.dumps(x)
            raise _bad(f"{where}: data[{i}] must be {json_what} for {spec.datatype}, got {shown[:40]}")
    if json_types is int:
        for i, x in enumerate(flat):
            if not -(2**63) <= x < 2**63:
                raise _bad(f"{where}: data[{i}] = {str(x)[:40]} is outside the {spec.datatype} range")
        return flat, offset
    try:  # a JSON integer literal is a number too; Python's arbitrary-size ints must fit a double
        return [float(x) for x in flat], offset
    except OverflowError:
        raise _bad(f"{where}: a value of data is outside the float64 range") from None


def encode_outputs(header: dict[str, Any], outputs: Sequence[tuple[TensorSpec, np.ndarray, bool]]) -> tuple[bytes, int | None]:
    """The response body and, when some output is binary, the JSON header's length (for Inference-Header-Content-Length).

    ``outputs``: (spec, values, binary) in response order; ``header`` (strings and JSON values) goes
    first, then ``outputs``. Written out rather than by ``json.dumps`` of the whole: it runs on every
    step, and the outputs' names, datatypes and shapes are the server's own constants; only the
    values are formatted (finite numbers: an action is checked finite before it is answered).
    """
    listed, blobs = [], []
    for spec, values, binary in outputs:
        arr = np.asarray(values, _DTYPES[spec.datatype][0])  # row-major already: the outputs are 1-D
        if binary:
            raw = arr.tobytes()
            listed.append(f'{_output_prefix(spec)},"parameters":{{"binary_data_size":{len(raw)}}}}}')
            blobs.append(raw)
        else:
            listed.append(f'{_output_prefix(spec)},"data":[{",".join(map(repr, arr.tolist()))}]}}')
    head_json = json.dumps(header, separators=(",", ":"))
    head = f'{head_json[:-1]}{"," if len(head_json) > 2 else ""}"outputs":[{",".join(listed)}]}}'.encode()
    if not blobs:
        return head, None
    return b"".join([head, *blobs]), len(head)


@cache
def _output_prefix(spec: TensorSpec) -> str:
    return json.dumps({"name": spec.name, "datatype": spec.datatype, "shape": list(spec.shape)}, separators=(",", ":"))[:-1]
