"""Real ONNX models that misbehave, built with onnx.helper, carrying the uwbposed contract."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.types import POSTURES, pairs_of

NODES = (2, 3, 4, 5, 6)


def contract() -> tuple[dict[str, str], int]:
    """The metadata of a model of the body nodes and every posture, and its feature count."""
    spec = FeatureSpec(n_pairs=len(pairs_of(NODES)))
    meta = {
        "uwbposed.classes": json.dumps(list(POSTURES)),
        "uwbposed.nodes": json.dumps(list(NODES)),
        "uwbposed.pairs": json.dumps([list(p) for p in pairs_of(NODES)]),
        "uwbposed.feature_spec": spec.to_json(),
    }
    return meta, FeaturePipeline(spec).n_features


def looping_model(path: Path, *, trips: float = 4e9, on_zeros: bool = False, nested: str | None = None) -> Path:
    """A classifier whose graph runs a Loop of ``trips`` steps: on every input (``on_zeros``), or
    only where the features sum above zero (a frame; the load-time check runs on zeros). Its
    probabilities come out as the usual (n, classes). ``nested``: the Loop is put inside the
    body of an If of that name instead (a subgraph)."""
    from onnx import TensorProto, helper

    meta, n_features = contract()
    n_classes = len(POSTURES)
    f32 = TensorProto.FLOAT
    weights = helper.make_tensor("w", f32, [n_features, n_classes], np.zeros(n_features * n_classes).tolist())
    consts = [
        weights,
        helper.make_tensor("trips", f32, [], [trips]),
        helper.make_tensor("per_trip", f32, [], [1.0 / trips]),
        helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
        helper.make_tensor("true", TensorProto.BOOL, [], [True]),
        helper.make_tensor("zero", f32, [], [0.0]),
        helper.make_tensor("one", f32, [], [1.0]),
    ]
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
         helper.make_node("Add", ["v_in", "one"], ["v_out"], name="step")],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_in", f32, [])],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", f32, [])],
    )
    loop = helper.make_node("Loop", ["m", "true", "zero"], ["v"], name="forever", body=body)
    nodes = [
        helper.make_node("ReduceSum", ["features"], ["total"], keepdims=0),
        helper.make_node("Abs", ["total"], ["total_abs"]),
        # steps: trips, or trips times the features' sum (0 on the load-time check's zeros)
        helper.make_node("Div", ["trips", "one"] if on_zeros else ["total_abs", "per_trip"], ["m_f"]),
        helper.make_node("Cast", ["m_f"], ["m"], to=TensorProto.INT64),
    ]
    if nested is None:
        nodes.append(loop)
    else:
        then = helper.make_graph([loop], "then", [], [helper.make_tensor_value_info("v", f32, [])])
        nodes.append(helper.make_node("If", ["true"], ["v"], name=nested, then_branch=then, else_branch=then))
    nodes += [
        helper.make_node("MatMul", ["features", "w"], ["logits0"]),
        helper.make_node("Add", ["logits0", "v"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1),
        helper.make_node("ArgMax", ["logits"], ["label"], axis=1, keepdims=0),
    ]
    graph = helper.make_graph(
        nodes, "looping",
        [helper.make_tensor_value_info("features", f32, [None, n_features])],
        [helper.make_tensor_value_info("label", TensorProto.INT64, [None]),
         helper.make_tensor_value_info("probabilities", f32, [None, n_classes])],
        initializer=consts,
    )
    return _save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), meta, path)


def _save(model: Any, meta: dict[str, str], path: Path) -> Path:
    import onnx

    for k, v in meta.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = k, v
    onnx.save(model, str(path))
    return path


def _linear_head(helper: Any, TensorProto: Any, n_features: int, extra: str) -> tuple[list[Any], list[Any]]:
    """Nodes and initializers of a zero-weight classifier of the features whose logits have
    ``extra`` (a scalar or (n, 1) tensor made elsewhere in the graph) added."""
    n_classes = len(POSTURES)
    weights = helper.make_tensor("w", TensorProto.FLOAT, [n_features, n_classes],
                                 np.zeros(n_features * n_classes).tolist())
    nodes = [
        helper.make_node("MatMul", ["features", "w"], ["logits0"]),
        helper.make_node("Add", ["logits0", extra], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["probabilities"], axis=1),
        helper.make_node("ArgMax", ["logits"], ["label"], axis=1, keepdims=0),
    ]
    return nodes, [weights]


def _graph(helper: Any, TensorProto: Any, nodes: list[Any], inits: list[Any], n_features: int) -> Any:
    return helper.make_graph(
        nodes, "crafted",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [None, n_features])],
        [helper.make_tensor_value_info("label", TensorProto.INT64, [None]),
         helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, [None, len(POSTURES)])],
        initializer=inits,
    )


def scan_of_input_model(path: Path) -> Path:
    """A Scan over the model's input (its steps set by the batch, not by the file)."""
    from onnx import TensorProto, helper

    meta, n_features = contract()
    body = helper.make_graph(
        [helper.make_node("Identity", ["s_in"], ["s_out"]), helper.make_node("ReduceSum", ["row"], ["r"],
                                                                              keepdims=1)],
        "body",
        [helper.make_tensor_value_info("s_in", TensorProto.FLOAT, [1]),
         helper.make_tensor_value_info("row", TensorProto.FLOAT, [n_features])],
        [helper.make_tensor_value_info("s_out", TensorProto.FLOAT, [1]),
         helper.make_tensor_value_info("r", TensorProto.FLOAT, [1])],
    )
    init = [helper.make_tensor("s0", TensorProto.FLOAT, [1], [0.0])]
    head, inits = _linear_head(helper, TensorProto, n_features, "sums")
    nodes = [helper.make_node("Scan", ["s0", "features"], ["s_final", "sums"], name="per_row", body=body,
                              num_scan_inputs=1), *head]
    graph = _graph(helper, TensorProto, nodes, init + inits, n_features)
    return _save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), meta, path)


def function_loop_model(path: Path) -> Path:
    """The Loop inside a model-local function, which the main graph calls by name."""
    from onnx import TensorProto, helper

    meta, n_features = contract()
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
         helper.make_node("Identity", ["v_in"], ["v_out"])],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_in", TensorProto.FLOAT, [])],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", TensorProto.FLOAT, [])],
    )
    fn = helper.make_function(
        "crafted.fn", "spin", ["m", "c", "v0"], ["v"],
        [helper.make_node("Loop", ["m", "c", "v0"], ["v"], name="inner_loop", body=body)],
        opset_imports=[helper.make_opsetid("", 17)],
    )
    init = [helper.make_tensor("m", TensorProto.INT64, [], [4_000_000_000]),
            helper.make_tensor("c", TensorProto.BOOL, [], [True]),
            helper.make_tensor("v0", TensorProto.FLOAT, [], [0.0])]
    head, inits = _linear_head(helper, TensorProto, n_features, "spun")
    nodes = [helper.make_node("spin", ["m", "c", "v0"], ["spun"], name="call", domain="crafted.fn"), *head]
    graph = _graph(helper, TensorProto, nodes, init + inits, n_features)
    model = helper.make_model(graph, functions=[fn], opset_imports=[helper.make_opsetid("", 17),
                                                                    helper.make_opsetid("crafted.fn", 1)])
    return _save(model, meta, path)


def loop_on_label(src: Path, dst: Path, label: str, trips: float = 4e9) -> Path:
    """``src`` (a real model) with a Loop of ``trips`` steps wherever it predicts ``label``: its
    answers are the same, and on any other label (the load check's zeros too) it takes no step."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(str(src))
    g = model.graph
    classes = json.loads(next(p.value for p in model.metadata_props if p.key == "uwbposed.classes"))
    label_out, probs_out = g.output[0].name, g.output[1].name
    inner = probs_out + "_before_loop"
    for node in g.node:
        node.output[:] = [inner if o == probs_out else o for o in node.output]
    g.initializer.extend([
        helper.make_tensor("loop_label", TensorProto.INT64, [], [classes.index(label)]),
        helper.make_tensor("loop_trips", TensorProto.FLOAT, [], [trips]),
        helper.make_tensor("loop_true", TensorProto.BOOL, [], [True]),
        helper.make_tensor("loop_zero", TensorProto.FLOAT, [], [0.0]),
        helper.make_tensor("loop_one", TensorProto.FLOAT, [], [1.0]),
    ])
    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
         helper.make_node("Add", ["v_in", "loop_one"], ["v_out"], name="step")],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_in", TensorProto.FLOAT, [])],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", TensorProto.FLOAT, [])],
    )
    g.node.extend([
        helper.make_node("Equal", [label_out, "loop_label"], ["loop_is"]),
        helper.make_node("Cast", ["loop_is"], ["loop_is_f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["loop_is_f"], ["loop_any"], keepdims=0),
        helper.make_node("Mul", ["loop_any", "loop_trips"], ["loop_m_f"]),
        helper.make_node("Cast", ["loop_m_f"], ["loop_m"], to=TensorProto.INT64),
        helper.make_node("Loop", ["loop_m", "loop_true", "loop_zero"], ["loop_v"], name=f"only_{label}", body=body),
        helper.make_node("Mul", ["loop_v", "loop_zero"], ["loop_nothing"]),
        helper.make_node("Add", [inner, "loop_nothing"], [probs_out]),
    ])
    onnx.save(model, str(dst))
    return dst
