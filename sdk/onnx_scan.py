"""Refuse ONNX models that reference data outside themselves, or that are not plain feed-forward
networks, without the ``onnx`` package.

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

:func:`find_refused_operator` refuses what onnxruntime would run without bound: control flow
(Loop, If, Scan, ...), operators whose output size comes from tensor values, other domains,
subgraph attributes.  It accepts only :data:`ALLOWED_OPERATORS`, before any session exists.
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



# -- operators --------------------------------------------------------------------------------
# A vforest model is a plain feed-forward CNN: no loops or branches, and every output's size follows
# from the input's shape and the model's own constants, never from values computed at run time.
# The list is what builder/export.py writes (VGG16 and EfficientNet-Lite0; gem, mac and flatten
# pooling; fp32 and int8 QDQ) plus the small graphs the tests build (AveragePool, Shape, ReduceProd),
# all in the default ONNX domain.
ALLOWED_OPERATORS = frozenset({
    "Add", "AveragePool", "Cast", "Clip", "Concat", "Constant", "ConstantOfShape", "Conv", "DequantizeLinear",
    "Flatten", "GlobalAveragePool", "Identity", "MaxPool", "Pad", "Pow", "QuantizeLinear", "ReduceMax",
    "ReduceMean", "ReduceProd", "Relu", "Reshape", "Shape", "Slice", "Transpose",
})
# Operators sized by the values of one input (its index): accepted only when those values are small
# constants of the model itself (EfficientNet's "same" padding: Constant -> ConstantOfShape -> Concat
# -> Reshape -> Slice -> Transpose -> Reshape -> Cast -> Pad).
_SIZED_BY = {"ConstantOfShape": 0, "Pad": 1}
# Operators that only move, select or re-type values, and how many leading inputs carry those values
# (None: all): a constant through them stays as small.  Reshape's and Slice's other inputs change
# which values pass, never how large they are.
_REARRANGING = {"Concat": None, "Reshape": 1, "Slice": 1, "Transpose": 1, "Cast": 1, "Identity": 1}
MAX_SIZING_VALUE = 64  # largest |pad| (or ConstantOfShape fill) a sizing constant may hold
MAX_CONSTANT_SHAPE = 1024  # elements a ConstantOfShape may make
_CONE_NODES = 64  # tensors visited back from one sizing input; the padding chains need under 20
_SMALL_TENSOR = 64  # elements of a constant read for its values

_MODEL_GRAPH, _MODEL_TRAINING, _MODEL_FUNCTIONS = 7, 20, 25
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE = 1, 5, 15
_NODE_INPUT, _NODE_OUTPUT, _NODE_OP_TYPE, _NODE_ATTRIBUTE, _NODE_DOMAIN = 1, 2, 4, 5, 7
_ATTR_NAME, _ATTR_I, _ATTR_T, _ATTR_G, _ATTR_INTS, _ATTR_GRAPHS, _ATTR_SPARSE, _ATTR_SPARSES = 1, 3, 5, 6, 8, 11, 22, 23
_T_DIMS, _T_TYPE, _T_INT32, _T_INT64, _T_RAW = 1, 2, 5, 7, 9
_INT32, _INT64 = 6, 7
_NAME_LIMIT = 64  # characters of a name quoted in a message


def _bytes_view(data) -> memoryview:
    buf = memoryview(data)
    if buf.format != "B" or buf.ndim != 1:
        buf = buf.cast("B")
    return buf


def _text(buf: memoryview, span: tuple[int, int]) -> str:
    return bytes(buf[span[0] : min(span[1], span[0] + 4 * _NAME_LIMIT)]).decode("utf-8", "replace")[:_NAME_LIMIT]


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _ints(buf: memoryview, wire: int, v, out: list) -> None:
    """Append the int64 values of one (packed or not) repeated varint field to ``out``, at most _SMALL_TENSOR+1."""
    if wire == 0:
        out.append(_signed(v))
    elif wire == 2:
        i, end = v
        while i < end and len(out) <= _SMALL_TENSOR:
            x, i = _varint(buf, i, end)
            out.append(_signed(x))


def _int_tensor(buf: memoryview, span: tuple[int, int]) -> "list[int] | None":
    """The values of a small int32/int64 TensorProto, or None for any other tensor."""
    dtype, raw, values, dims = None, None, [], []
    for field, wire, v in _fields(buf, *span):
        if field == _T_TYPE and wire == 0:
            dtype = v
        elif field == _T_DIMS:
            _ints(buf, wire, v, dims)
        elif field in (_T_INT32, _T_INT64):
            _ints(buf, wire, v, values)
        elif field == _T_RAW and wire == 2:
            raw = v
    if dtype not in (_INT32, _INT64) or len(dims) > 8:
        return None
    count = 1
    for d in dims:
        count *= d
    if not 0 <= count <= _SMALL_TENSOR:
        return None
    if raw is not None:
        width = 4 if dtype == _INT32 else 8
        if raw[1] - raw[0] != count * width:
            return None
        b = bytes(buf[raw[0] : raw[1]])
        return [int.from_bytes(b[k : k + width], "little", signed=True) for k in range(0, len(b), width)]
    return values if len(values) == count else None


class _Node:
    __slots__ = ("domain", "op_type", "inputs", "outputs", "nested", "big_pads", "span")

    def __init__(self, buf: memoryview, span: tuple[int, int]):
        self.span, self.domain, self.op_type, self.nested, self.big_pads = span, "", "", None, False
        self.inputs: list[bytes] = []
        self.outputs: list[bytes] = []
        for field, wire, v in _fields(buf, *span):
            if wire != 2:
                continue
            if field == _NODE_INPUT:
                self.inputs.append(bytes(buf[v[0] : v[1]]))
            elif field == _NODE_OUTPUT:
                self.outputs.append(bytes(buf[v[0] : v[1]]))
            elif field == _NODE_OP_TYPE:
                self.op_type = _text(buf, v)
            elif field == _NODE_DOMAIN:
                self.domain = _text(buf, v)
            elif field == _NODE_ATTRIBUTE:
                name, nested, ints = "", False, []
                for f, w, a in _fields(buf, *v):
                    if f == _ATTR_NAME and w == 2:
                        name = _text(buf, a)
                    elif f in (_ATTR_G, _ATTR_GRAPHS, _ATTR_SPARSE, _ATTR_SPARSES):
                        nested = True
                    elif f == _ATTR_INTS:
                        _ints(buf, w, a, ints)
                if nested and self.nested is None:
                    self.nested = name
                # a pads attribute (Conv, MaxPool, AveragePool, Pad before opset 11) grows the output by its values
                if name == "pads" and any(abs(x) > MAX_SIZING_VALUE for x in ints):
                    self.big_pads = True
        if self.domain == "ai.onnx":
            self.domain = ""

    def attribute_values(self, buf: memoryview) -> "dict[str, list[int] | None]":
        """name -> int values of each attribute that holds ints or a small int tensor (None for anything else)."""
        out: dict[str, "list[int] | None"] = {}
        for field, wire, v in _fields(buf, *self.span):
            if field != _NODE_ATTRIBUTE or wire != 2:
                continue
            name, values, other = "", [], False
            for f, w, a in _fields(buf, *v):
                if f == _ATTR_NAME and w == 2:
                    name = _text(buf, a)
                elif f in (_ATTR_I, _ATTR_INTS):
                    _ints(buf, w, a, values)
                elif f == _ATTR_T and w == 2:
                    t = _int_tensor(buf, a)
                    other = other or t is None
                    values.extend(t or [])
                elif f not in (20, 13):  # type, doc_string
                    other = True
            out[name] = None if other or name in out else values  # a repeated name counts as unreadable
        return out


def _describe_op(node: _Node) -> str:
    return f"operator {node.op_type!r}" + (f" (domain {node.domain!r})" if node.domain else "")


def _constant_values(buf, producers, initializers, name: bytes, before: int) -> "list[int] | None":
    """The values of tensor ``name`` when it is a small int constant (an initialiser, or a Constant node
    before node ``before``), else None."""
    if name in initializers:
        return _int_tensor(buf, initializers[name]) if name not in producers else None
    index, node = producers.get(name, (before, None))
    if index >= before or node.op_type != "Constant":
        return None
    attrs = node.attribute_values(buf)
    values = attrs.get("value", attrs.get("value_int", attrs.get("value_ints")))
    return values if len(attrs) == 1 else None


def _small_constant(buf, producers, initializers, name: bytes, before: int) -> bool:
    """Whether tensor ``name``, read by node ``before``, is computed from the model's own small int constants by
    rearranging operators only.  Each step goes to an earlier node (graphs are topologically sorted), so a
    cycle is never followed."""
    todo, seen, visits = [(name, before)], set(), 0
    while todo:
        t, consumer = todo.pop()
        visits += 1
        if visits > _CONE_NODES:
            return False
        if t in seen:
            continue
        seen.add(t)
        values = _constant_values(buf, producers, initializers, t, consumer)
        if values is not None:
            if any(abs(v) > MAX_SIZING_VALUE for v in values):
                return False
            continue
        index, node = producers.get(t, (consumer, None))
        if index >= consumer or t in initializers:
            return False  # a graph input, a tensor made later or twice, or nothing's output
        if node.op_type == "ConstantOfShape":  # its own shape is checked where it stands; its fill must be small
            fill = node.attribute_values(buf).get("value", [0])
            if fill is None or any(abs(v) > MAX_SIZING_VALUE for v in fill):
                return False
            continue
        if node.op_type not in _REARRANGING:
            return False
        n = _REARRANGING[node.op_type]
        todo.extend((i, index) for i in (node.inputs if n is None else node.inputs[:n]))
    return True


def _sizing_problem(buf, producers, initializers, node: _Node, index: int) -> "str | None":
    i = _SIZED_BY[node.op_type]
    if len(node.inputs) <= i or not node.inputs[i]:
        return None  # the input is optional (Pad without pads pads nothing); onnxruntime checks the rest
    name = node.inputs[i]
    if node.op_type == "ConstantOfShape":
        shape = _constant_values(buf, producers, initializers, name, index)
        if shape is None:
            return "a shape that is not a constant of the model"
        count = 1
        for d in shape:
            count *= max(d, 0)
        if count > MAX_CONSTANT_SHAPE:
            return f"a constant shape of {count} elements (at most {MAX_CONSTANT_SHAPE})"
        return None
    if not _small_constant(buf, producers, initializers, name, index):
        return f"pads that are not small constants of the model (|pad| <= {MAX_SIZING_VALUE})"
    return None


def find_refused_operator(data) -> "str | None":
    """What first keeps the ONNX model ``data`` from being a plain feed-forward network, or None.

    Refused: an operator not in :data:`ALLOWED_OPERATORS` (default ONNX domain only), an attribute holding a
    subgraph or a sparse tensor, a ConstantOfShape or Pad sized by anything but small constants of
    the model, sparse initialisers, model-local functions and training graphs.  Subgraphs are
    refused, never entered, so the scan is one pass over the main graph plus at most
    :data:`_CONE_NODES` nodes per sizing input.  Raises :class:`MalformedModelError` when ``data``
    is not a well-formed ModelProto with a graph.
    """
    buf = _bytes_view(data)
    graphs = []  # protobuf merges a message field given more than once: the graph is all of them, in order
    for field, wire, v in _fields(buf, 0, len(buf)):
        if field == _MODEL_FUNCTIONS:
            return "model-local functions"
        if field == _MODEL_TRAINING:
            return "training graphs (training_info)"
        if field == _MODEL_GRAPH and wire == 2:
            graphs.append(v)
    if not graphs:
        raise MalformedModelError("not an ONNX model (no graph)")
    nodes: list[_Node] = []
    initializers: dict[bytes, tuple[int, int]] = {}
    for field, wire, v in (f for graph in graphs for f in _fields(buf, *graph)):
        if wire != 2:
            continue
        if field == _GRAPH_SPARSE:
            return "a sparse initialiser"
        if field == _GRAPH_NODE:
            node = _Node(buf, v)
            if node.domain or node.op_type not in ALLOWED_OPERATORS:
                return _describe_op(node)
            if node.nested is not None:
                return f"a subgraph or sparse tensor in attribute {node.nested!r} of {_describe_op(node)}"
            if node.big_pads:
                return f"{_describe_op(node)} with pads over {MAX_SIZING_VALUE} (attribute 'pads')"
            nodes.append(node)
        elif field == _GRAPH_INITIALIZER:
            for f, w, t in _fields(buf, *v):
                if f == 8 and w == 2:  # TensorProto.name
                    initializers[bytes(buf[t[0] : t[1]])] = v
    producers = {out: (i, node) for i, node in enumerate(nodes) for out in node.outputs}
    for i, node in enumerate(nodes):
        if node.op_type in _SIZED_BY:
            problem = _sizing_problem(buf, producers, initializers, node, i)
            if problem is not None:
                return f"{_describe_op(node)} with {problem}"
    return None


def model_operators(data) -> "list[tuple[str, str]]":
    """(domain, op_type) of every node of the main graph, in order ("" is the default domain)."""
    buf = _bytes_view(data)
    out = []
    for field, wire, v in _fields(buf, 0, len(buf)):
        if field == _MODEL_GRAPH and wire == 2:
            for f, w, n in _fields(buf, *v):
                if f == _GRAPH_NODE and w == 2:
                    node = _Node(buf, n)
                    out.append((node.domain, node.op_type))
    return out
