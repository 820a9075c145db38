"""ReLU policies as ONNX graphs, the exchange format of neural-network verification (VNN-COMP).

:func:`load_onnx` reads a chain of ``Gemm`` (or ``MatMul`` followed by ``Add``) and ``Relu`` nodes
whose weights are initializers, from the one graph input to the one graph output, into a
:class:`shield.relu.ReLUNetwork`; any other operator (``Sigmoid``, ``Tanh``, ``Flatten``,
``Constant``, ...) is refused with a ``ValueError`` that names the file, the operator and the
node. ``Gemm``'s attributes are applied as the operator defines them, ``Y = alpha A B' + beta C``
with ``B' = B^T`` when ``transB = 1``: the layer is ``W = alpha B'^T``, ``b = beta C``
(``transA = 1`` is refused: it would transpose the batch).

:func:`save_onnx` writes ``Gemm`` (``transB = 1``, so the initializer is ``W`` itself) and ``Relu``
nodes with float64 initializers, float64 input ``state`` ``(batch, input_dim)`` and output
``control`` ``(batch, output_dim)``, opset 17 and IR version 8 (read by onnxruntime 1.12 and
later, which runs ``Gemm`` and ``Relu`` in float64 on the CPU). Float64 keeps the round trip
exact: the loaded network has the very same bits, so the same
:meth:`~shield.relu.ReLUNetwork.sha256`, and a certificate of the ``.npz`` certifies the
``.onnx``.

Both need the ``onnx`` package (the optional extra: ``pip install 'rebar-env[onnx]'``), imported
when first called.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.files import atomic_write
from shield.errors import MissingExtraError
from shield.relu import ReLUNetwork

__all__ = ["IR_VERSION", "OPSET", "load_onnx", "save_onnx"]

OPSET = 17
"""The ONNX opset :func:`save_onnx` writes (``Gemm`` is opset 13's, ``Relu`` opset 14's)."""
IR_VERSION = 8
"""The ONNX IR version :func:`save_onnx` writes (that of opset 17; onnxruntime >= 1.12)."""
_SUPPORTED = "a ReLU policy graph has only Gemm (or MatMul followed by Add) and Relu nodes"


def _require_onnx(path: Path, what: str) -> Any:
    try:
        import onnx
    except ModuleNotFoundError as err:
        if err.name != "onnx":
            raise
        raise MissingExtraError(
            f"{path}: {what} ONNX needs the onnx package: pip install 'rebar-env[onnx]'",
            name="onnx",
            extra="onnx",
        ) from None
    return onnx


def _node_name(node: Any, k: int) -> str:
    return f"node {node.name!r}" if node.name else f"node #{k} (unnamed)"


def load_onnx(path: str | os.PathLike, input_dim: int | None = None) -> ReLUNetwork:
    """Read an ONNX graph of ``Gemm`` / ``MatMul`` + ``Add`` and ``Relu`` nodes as a ReLU network.

    The graph must be a chain: one input, then linear layers with one ``Relu`` between each two,
    and the last linear layer's result as the one output. Weights and biases are initializers of
    any float type, read as float64. A ``MatMul`` without an ``Add`` after it has a zero bias.

    :param path: the ``.onnx`` file.
    :param input_dim: if given, the input size the scenario needs (checked, error names the file).
    :return: the network (``source`` is the path).
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a readable ONNX file, an unsupported operator (named with its node),
        a graph that is not such a chain, or the wrong input size.
    :raises shield.errors.MissingExtraError: the ``onnx`` package is not installed.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file not found: {path}")
    onnx = _require_onnx(path, "reading")
    from google.protobuf.message import DecodeError
    from onnx import helper, numpy_helper

    try:
        model = onnx.load(str(path))
    except (DecodeError, OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable ONNX file ({err})") from None
    graph = model.graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    inputs = [i.name for i in graph.input if i.name not in init]
    outputs = [o.name for o in graph.output]
    if len(inputs) != 1 or len(outputs) != 1:
        raise ValueError(
            f"{path}: a policy graph has one input (the state) and one output (the control), "
            f"got inputs {inputs} and outputs {outputs}"
        )

    def weight(name: str, node: Any, k: int) -> NDArray[np.float64]:
        if name not in init:
            raise ValueError(
                f"{path}: {_node_name(node, k)} ({node.op_type}): input {name!r} is not an "
                "initializer; weights and biases must be constant initializers"
            )
        value = init[name]
        if not np.issubdtype(value.dtype, np.floating):
            raise ValueError(
                f"{path}: {_node_name(node, k)} ({node.op_type}): initializer {name!r} is "
                f"{value.dtype}, not a float type"
            )
        return value.astype(np.float64)

    def bias(value: NDArray[np.float64], out: int, node: Any, k: int) -> NDArray[np.float64]:
        try:  # the same bias for every row of the batch
            return np.broadcast_to(value, (1, out))[0].copy()
        except ValueError:
            raise ValueError(
                f"{path}: {_node_name(node, k)} ({node.op_type}): bias of shape {value.shape} "
                f"does not broadcast to ({out},)"
            ) from None

    nodes = list(graph.node)
    weights: list[NDArray[np.float64]] = []
    biases: list[NDArray[np.float64]] = []
    current = inputs[0]
    after_relu = True  # the graph input is where a linear layer may start
    k = 0
    while k < len(nodes):
        node = nodes[k]
        name, op = _node_name(node, k), node.op_type
        if op not in ("Gemm", "MatMul", "Relu"):
            hint = " (Add only as the bias of a MatMul)" if op == "Add" else ""
            raise ValueError(f"{path}: {name}: unsupported operator {op}; {_SUPPORTED}{hint}")
        if len(node.output) != 1 or not node.input or node.input[0] != current:
            raise ValueError(
                f"{path}: {name} ({op}): the graph is not a chain (its first input is "
                f"{list(node.input)[:1]}, expected {current!r}); {_SUPPORTED}, one after another"
            )
        if op == "Relu":
            if after_relu:
                raise ValueError(f"{path}: {name} (Relu): a Relu must follow a linear layer")
            after_relu = True
            current = node.output[0]
            k += 1
            continue
        if not after_relu:
            raise ValueError(
                f"{path}: {name} ({op}): two linear layers without a Relu between them"
            )
        if len(node.input) < 2:
            raise ValueError(f"{path}: {name} ({op}): needs a weight input")
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        mat = weight(node.input[1], node, k)
        if mat.ndim != 2:
            raise ValueError(
                f"{path}: {name} ({op}): weight {node.input[1]!r} has shape {mat.shape}, need 2-D"
            )
        if op == "Gemm":
            if int(attrs.get("transA", 0)):
                raise ValueError(f"{path}: {name} (Gemm): transA = 1 is not supported")
            alpha = float(attrs.get("alpha", 1.0))
            beta = float(attrs.get("beta", 1.0))
            w = mat if int(attrs.get("transB", 0)) else mat.T  # (out, in)
            if alpha != 1.0:
                w = alpha * w
            b = np.zeros(w.shape[0])
            if len(node.input) > 2 and node.input[2]:
                b = bias(weight(node.input[2], node, k), w.shape[0], node, k)
                if beta != 1.0:
                    b = beta * b
            current = node.output[0]
            k += 1
        else:  # MatMul, then an optional Add of a constant bias
            w = mat.T
            b = np.zeros(w.shape[0])
            current = node.output[0]
            k += 1
            if k < len(nodes) and nodes[k].op_type == "Add" and current in nodes[k].input:
                add = nodes[k]
                others = [i for i in add.input if i != current]
                if len(add.input) != 2 or len(others) != 1 or len(add.output) != 1:
                    raise ValueError(
                        f"{path}: {_node_name(add, k)} (Add): expected the MatMul's result plus "
                        "one constant bias"
                    )
                b = bias(weight(others[0], add, k), w.shape[0], add, k)
                current = add.output[0]
                k += 1
        weights.append(np.ascontiguousarray(w))
        biases.append(b)
        after_relu = False
    if not weights:
        raise ValueError(f"{path}: no Gemm or MatMul node found; {_SUPPORTED}")
    if after_relu:
        raise ValueError(f"{path}: the graph ends with a Relu; the last layer must be linear")
    if current != outputs[0]:
        raise ValueError(
            f"{path}: the chain ends in {current!r} but the graph's output is {outputs[0]!r}"
        )
    net = ReLUNetwork(tuple(weights), tuple(biases), source=str(path))
    if input_dim is not None and net.input_dim != input_dim:
        raise ValueError(
            f"{path}: the policy takes {net.input_dim} inputs but the scenario's joint state has "
            f"{input_dim}"
        )
    return net


def save_onnx(net: ReLUNetwork, path: str | os.PathLike) -> Path:
    """Write ``net`` as an ONNX graph of ``Gemm`` and ``Relu`` nodes, float64, atomically.

    The input is ``state`` ``(batch, input_dim)``, the output ``control`` ``(batch,
    output_dim)``, both float64 (cast float32 observations before running it); layer ``k`` is
    node ``layer<k>`` with initializers ``W<k>`` (out x in, ``transB = 1``) and ``b<k>``. The
    model's metadata holds the weights' ``sha256``.

    :param net: the network.
    :param path: the file (``.onnx``).
    :return: the path.
    :raises shield.errors.MissingExtraError: the ``onnx`` package is not installed.
    """
    path = Path(path)
    onnx = _require_onnx(path, "writing")
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []
    current = "state"
    last = len(net.weights) - 1
    for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        inits.append(numpy_helper.from_array(np.ascontiguousarray(w, dtype=np.float64), f"W{k}"))
        inits.append(numpy_helper.from_array(np.ascontiguousarray(b, dtype=np.float64), f"b{k}"))
        out = "control" if k == last else f"z{k}"
        nodes.append(helper.make_node("Gemm", [current, f"W{k}", f"b{k}"], [out],
                                      name=f"layer{k}", transB=1))  # fmt: skip
        current = out
        if k < last:
            nodes.append(helper.make_node("Relu", [out], [f"h{k}"], name=f"relu{k}"))
            current = f"h{k}"
    graph = helper.make_graph(
        nodes,
        "relu_policy",
        [helper.make_tensor_value_info("state", TensorProto.DOUBLE, ["batch", net.input_dim])],
        [helper.make_tensor_value_info("control", TensorProto.DOUBLE, ["batch", net.output_dim])],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="rebar-env",
        doc_string="u = W_L relu(... relu(W_0 y + b_0)) + b_L (a ReLU policy of rebar-env)",
    )
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"sha256": net.sha256(), "source": net.source})
    onnx.checker.check_model(model)
    return atomic_write(path, lambda tmp: onnx.save(model, tmp), suffix=".onnx")
