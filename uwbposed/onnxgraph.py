"""What a model file's graph runs, read from its bytes before onnxruntime is given it.

The daemon's install has onnxruntime and not the ``onnx`` package (it is the train extra's: it and
its protobuf runtime are 23 MB installed on x86_64 that the daemon has no other use for), so the ModelProto is read
here with a protobuf wire-format reader of its own: only the few fields that say which operators
run (``onnx/onnx.proto``'s field numbers, stable since ONNX 1.0), every other field skipped by its
length, never copied. It finds every node: the main graph's, those of every subgraph (a node's
graph attributes: Loop's, Scan's and If's bodies), every model-local function's, and the
training-info graphs'.

:func:`refusal` names the first node whose operator is not one of :data:`ALLOWED_OPS` (what the
project's exporters write for each model family it trains: KNN, SVM, MLP, logistic regression
and the ``ours`` model with its stance gates, enrolled or not; ``benchmarks/model_ops.py`` lists
them), and a tensor whose data lives in an external file. Control flow (Loop, Scan, If) and ops
that make tensors of any size from a small input are not on the list: a model file must not be
able to run for as long as it likes on a frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

# (domain, op_type): every operator the project's exporters write (skl2onnx at TARGET_OPSET for
# the scikit-learn families, the stance gates of training/ours.py, the enrolled models' trees), and
# the Scaler and Normalizer of a standard-scaled pipeline. ``benchmarks/model_ops.py`` prints what
# each family's export holds.
ALLOWED_OPS: frozenset[tuple[str, str]] = frozenset(
    [("ai.onnx.ml", op) for op in (
        "ArrayFeatureExtractor", "LinearClassifier", "Normalizer", "Scaler", "SVMClassifier",
        "TreeEnsembleClassifier",
    )]
    + [("", op) for op in (
        "Abs", "Add", "ArgMax", "Cast", "Concat", "Div", "Equal", "Flatten", "Greater", "Identity", "Less",
        "MatMul", "Mul", "Neg", "Pow", "ReduceSum", "Relu", "Reshape", "Softmax", "Sub", "Sum", "TopK",
        "Transpose",
    )]
)
# skl2onnx's KNN computes its distances with a Scan over the training rows. A Scan is allowed
# where its number of steps is fixed by the file: in the main graph (not in a subgraph), every
# scanned input an initializer, and its body of allowed ops without subgraphs of its own.
SCAN = ("", "Scan")
CONTROL_FLOW = frozenset({("", "Loop"), ("", "If"), SCAN})
MAX_DEPTH = 16  # subgraphs in subgraphs: far more than any real model; a deeper file is refused


class GraphError(ValueError):
    """The bytes are not a ModelProto this reader can follow (one sentence)."""


@dataclass(frozen=True)
class Node:
    domain: str
    op_type: str
    name: str
    where: str  # "graph", "function 'f'", "subgraph of node 'n'", "training info"
    depth: int  # 0 in the main graph, 1 in a subgraph of one of its nodes, ...
    inputs: tuple[str, ...] = ()
    scan_inputs: int = 0  # the num_scan_inputs attribute (Scan)
    subgraphs: int = 0  # graph attributes (a body)

    @property
    def op(self) -> tuple[str, str]:
        return ("" if self.domain == "ai.onnx" else self.domain, self.op_type)

    def label(self, kind: str = "") -> str:
        op = f"{self.domain}.{self.op_type}" if self.domain else self.op_type
        node = f"node {self.name!r}" if self.name else "an unnamed node"
        where = "the main graph" if self.where == "graph" else f"the {self.where}"
        return f"op {op}{kind} in {node} of {where}"


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise GraphError("a varint runs past its message")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _fields(buf: memoryview) -> Iterator[tuple[int, int, memoryview | int]]:
    """(field number, wire type, value) of a message: a length-delimited value as a view of its
    bytes (not copied), a varint as its int; fixed-width values as 0 (never looked at here)."""
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
            yield number, wire, value
        elif wire == 2:
            length, i = _varint(buf, i)
            if length > n - i:
                raise GraphError("a field runs past its message (a truncated file?)")
            yield number, wire, buf[i : i + length]
            i += length
        elif wire == 1:
            i += 8
            yield number, wire, 0
        elif wire == 5:
            i += 4
            yield number, wire, 0
        else:  # groups (3, 4) are not in ONNX; 6 and 7 are no wire type
            raise GraphError(f"wire type {wire} of field {number} is not in an ONNX model")
        if i > n:
            raise GraphError("a field runs past its message (a truncated file?)")


def _text(value: memoryview | int) -> str:
    return bytes(value).decode("utf-8", "replace") if isinstance(value, memoryview) else ""


def _message(value: memoryview | int) -> memoryview:
    if not isinstance(value, memoryview):
        raise GraphError("a message field holds a number")
    return value


class _Reader:
    def __init__(self) -> None:
        self.nodes: list[Node] = []
        self.initializers: set[str] = set()  # of the main graph
        self.external: list[str] = []  # tensors whose data is in another file

    def model(self, buf: memoryview) -> None:
        for number, _, value in _fields(buf):
            if number == 7:  # graph
                self.graph(_message(value), "graph", 0)
            elif number == 25:  # functions
                self.function(_message(value))
            elif number == 20:  # training_info: initialization (1), algorithm (2)
                for sub, _, g in _fields(_message(value)):
                    if sub in (1, 2):
                        self.graph(_message(g), "training info", 1)

    def graph(self, buf: memoryview, where: str, depth: int) -> None:
        if depth > MAX_DEPTH:
            raise GraphError(f"subgraphs nested over {MAX_DEPTH} deep")
        for number, _, value in _fields(buf):
            if number == 1:  # node
                self.node(_message(value), where, depth)
            elif number in (5, 15):  # initializer, sparse_initializer
                name = self.tensor(_message(value), number == 15)
                if depth == 0 and where == "graph":
                    self.initializers.add(name)

    def function(self, buf: memoryview) -> None:
        fields = list(_fields(buf))
        name = next((_text(v) for n, _, v in fields if n == 1), "")
        for number, _, value in fields:
            if number == 7:  # node
                self.node(_message(value), f"function {name!r}", 1)

    def node(self, buf: memoryview, where: str, depth: int) -> None:
        op = domain = name = ""
        inputs: list[str] = []
        attributes: list[memoryview] = []
        for number, _, value in _fields(buf):
            if number == 1:
                inputs.append(_text(value))
            elif number == 4:
                op = _text(value)
            elif number == 7:
                domain = _text(value)
            elif number == 3:
                name = _text(value)
            elif number == 5:
                attributes.append(_message(value))
        bodies: list[memoryview] = []
        scan_inputs = 0
        for attribute in attributes:
            attr_name, ints = "", 0
            for number, _, value in _fields(attribute):
                if number == 1:
                    attr_name = _text(value)
                elif number == 3 and isinstance(value, int):  # i
                    ints = value
                elif number in (6, 11):  # g, graphs
                    bodies.append(_message(value))
                elif number in (5, 10):  # t, tensors
                    self.tensor(_message(value), False)
                elif number in (22, 23):  # sparse_tensor, sparse_tensors
                    self.tensor(_message(value), True)
            if attr_name == "num_scan_inputs":
                scan_inputs = ints
        self.nodes.append(Node(domain, op, name, where, depth, tuple(inputs), scan_inputs, len(bodies)))
        for body in bodies:
            self.graph(body, f"subgraph of node {name or op!r}", depth + 1)

    def tensor(self, buf: memoryview, sparse: bool) -> str:
        """The tensor's name (a sparse one's: its values'); notes external data."""
        name = ""
        for number, _, value in _fields(buf):
            if sparse and number == 1:  # values (its name is the sparse tensor's)
                name = self.tensor(_message(value), False)
            elif sparse and number == 2:  # indices
                self.tensor(_message(value), False)
            elif not sparse and number == 8:
                name = _text(value)
            elif not sparse and number == 14 and value == 1:  # data_location: EXTERNAL
                self.external.append(name)
        return name


def nodes(data: bytes) -> tuple[list[Node], set[str], list[str]]:
    """Every node of a serialized ModelProto (the main graph, subgraphs, functions, training
    info), the names of the main graph's initializers, and those of tensors whose data is in an
    external file. GraphError if the bytes cannot be followed."""
    reader = _Reader()
    reader.model(memoryview(data))
    return reader.nodes, reader.initializers, reader.external


def refusal(data: bytes) -> str | None:
    """Why the model must not be run (one sentence naming the op and its node), or None."""
    try:
        found, initializers, external = nodes(data)
    except GraphError as exc:
        return f"not a loadable ONNX model ({exc})"
    if not any(n.depth == 0 for n in found):
        return "the model's graph has no nodes"
    scan_bodies = {f"subgraph of node {n.name or n.op_type!r}" for n in found if n.op == SCAN and n.depth == 0}
    # Control flow first: it is what makes a graph run long, so it is what the line names.
    found = sorted(found, key=lambda n: n.op not in CONTROL_FLOW)
    for n in found:
        if n.op == SCAN:
            scanned = n.inputs[len(n.inputs) - n.scan_inputs:] if n.scan_inputs > 0 else ()
            not_fixed = [x for x in scanned if x not in initializers]
            if n.depth or n.where != "graph" or n.subgraphs != 1 or not scanned or not_fixed:
                why = (f"it scans {not_fixed[0]!r}, which is not one of the model's initializers" if not_fixed
                       else "a Scan is allowed only in the main graph, over initializers")
                return f"{n.label()}: {why}; a model's Scan must take a number of steps fixed by the file"
            continue
        if n.op not in ALLOWED_OPS:
            kind = " (control flow)" if n.op in CONTROL_FLOW else ""
            return (f"{n.label(kind)} is not an op the uwbposed exporters write; a model may use only "
                    "those (a graph must not run for as long as it likes)")
        if n.subgraphs:
            return f"{n.label()} carries a graph attribute; only a Scan has a body"
        if n.depth and n.where not in scan_bodies:
            return f"{n.label()}: only a Scan's body may hold nodes outside the main graph"
        if n.depth > 1:
            return f"{n.label()}: a Scan's body must not hold subgraphs"
    if external:
        return f"tensor {external[0]!r} keeps its data in an external file; a uwbposed model is one file"
    return None
