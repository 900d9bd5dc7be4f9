"""Refuse ONNX models that reference data outside themselves, without the ``onnx`` package.

An ONNX tensor may keep its values in "external data": a file named by a relative path
(``external_data`` entries, ``data_location = EXTERNAL``).  onnxruntime resolves that path
against the model's folder, or the working directory for a model given as bytes, and reads
the file into the weights.  A bundle supplies both its model and the model's hash, so the
hash proves nothing about such a file: the runtime accepts only self-contained models.

:func:`find_external_data` walks the protobuf wire format along every path that can hold a
``TensorProto`` (graph initialisers, sparse initialisers, node attributes, subgraphs,
functions, training graphs).  The walk is iterative, visits each byte at most once per
nesting level, and stops at :data:`MAX_NESTING` levels of subgraphs.  Written by hand
because the runtime cannot depend on ``onnx``, and onnxruntime has no option to refuse
external data.
"""

from __future__ import annotations

MAX_NESTING = 64  # subgraph levels (an If inside a Loop inside ...); real models use a handful

# message kind -> {field number: message kind of that (length-delimited) field}; field numbers
# from onnx.proto (ModelProto, GraphProto, NodeProto, AttributeProto, FunctionProto, ...).
_SCHEMA: dict[str, dict[int, str]] = {
    "model": {7: "graph", 20: "training", 25: "function"},
    "training": {1: "graph", 2: "graph"},
    "graph": {1: "node", 5: "tensor", 15: "sparse"},
    "node": {5: "attribute"},
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "function": {7: "node", 11: "attribute"},
    "sparse": {1: "tensor", 2: "tensor"},
    "tensor": {},
}
_TENSOR_NAME, _TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION = 8, 13, 14
_ENTRY_KEY, _ENTRY_VALUE = 1, 2
_EXTERNAL = 1


class MalformedModelError(ValueError):
    """The bytes are not a well-formed ONNX ModelProto."""


def _varint(buf: memoryview, i: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= end or shift > 63:
            raise MalformedModelError("malformed protobuf (truncated or overlong varint)")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: memoryview, start: int, end: int):
    """(field number, wire type, value or (start, end) of a length-delimited value) of one message."""
    i = start
    while i < end:
        key, i = _varint(buf, i, end)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise MalformedModelError("malformed protobuf (field number 0)")
        if wire == 0:
            value, i = _varint(buf, i, end)
            yield field, wire, value
        elif wire == 1:
            i += 8
            yield field, wire, None
        elif wire == 5:
            i += 4
            yield field, wire, None
        elif wire == 2:
            n, i = _varint(buf, i, end)
            if n > end - i:
                raise MalformedModelError("malformed protobuf (a field runs past its message)")
            yield field, wire, (i, i + n)
            i += n
        else:
            raise MalformedModelError(f"malformed protobuf (wire type {wire})")
    if i != end:
        raise MalformedModelError("malformed protobuf (a field runs past its message)")


def _entry(buf: memoryview, span: tuple[int, int]) -> tuple[str, str]:
    key = value = ""
    for field, wire, v in _fields(buf, *span):
        if wire == 2 and field in (_ENTRY_KEY, _ENTRY_VALUE):
            text = bytes(buf[v[0] : min(v[1], v[0] + 256)]).decode("utf-8", "replace")
            key, value = (text, value) if field == _ENTRY_KEY else (key, text)
    return key, value


def _tensor_reference(buf: memoryview, start: int, end: int) -> "str | None":
    """A description of the tensor's external reference, or None when its data is inline."""
    name, location, external = "", "", False
    for field, wire, v in _fields(buf, start, end):
        if field == _TENSOR_NAME and wire == 2:
            name = bytes(buf[v[0] : min(v[1], v[0] + 128)]).decode("utf-8", "replace")
        elif field == _TENSOR_EXTERNAL_DATA and wire == 2:
            external = True
            key, value = _entry(buf, v)
            if key == "location":
                location = value
        elif field == _TENSOR_DATA_LOCATION and wire == 0 and v == _EXTERNAL:
            external = True
    if not external:
        return None
    where = f" -> {location!r}" if location else ""
    return f"tensor {name!r}{where}"


def find_external_data(data) -> "str | None":
    """The first tensor of the ONNX model ``data`` that references external data, or None.

    Raises :class:`MalformedModelError` when ``data`` is not a well-formed ModelProto with a graph.
    """
    buf = memoryview(data)
    if buf.format != "B" or buf.ndim != 1:
        buf = buf.cast("B")
    stack: list[tuple[str, int, int, int]] = [("model", 0, len(buf), 0)]
    has_graph = False
    while stack:
        kind, start, end, depth = stack.pop()
        if kind == "tensor":
            ref = _tensor_reference(buf, start, end)
            if ref is not None:
                return ref
            continue
        children = _SCHEMA[kind]
        for field, wire, v in _fields(buf, start, end):
            child = children.get(field)
            if child is None:
                continue
            if wire != 2:
                raise MalformedModelError(f"malformed ONNX model (field {field} of a {kind} is not a message)")
            if kind == "model" and child == "graph":
                has_graph = True
            nested = depth + (1 if child == "graph" else 0)
            if nested > MAX_NESTING:
                raise MalformedModelError(f"ONNX model nests subgraphs more than {MAX_NESTING} levels deep")
            stack.append((child, v[0], v[1], nested))
    if not has_graph:
        raise MalformedModelError("not an ONNX model (no graph)")
    return None
