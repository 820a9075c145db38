"""ONNX in and out (:mod:`shield.onnx`): the round trip, onnxruntime as the judge of what a graph
computes, refused operators, and ``rebar verify`` / ``rebar export`` with ONNX policies.

The graphs of other producers are built here with ``onnx.helper`` (transB = 0 / 1, alpha, beta,
MatMul + Add); what they compute is onnxruntime's answer, never our own reading of the operator.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from rebar_env.scenarios import make_scenario
from shield.certificate import load_certificate
from shield.errors import MissingExtraError
from shield.network import ReLUNetwork, load_network, save_network
from shield.onnx import IR_VERSION, OPSET, load_onnx, save_onnx
from training.cli import main

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

RNG = np.random.default_rng(19)


def random_net(sizes=(8, 6, 5, 2), seed: int = 0) -> ReLUNetwork:
    r = np.random.default_rng(seed)
    return ReLUNetwork(
        tuple(r.normal(size=(o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)),
        tuple(r.normal(size=o) for o in sizes[1:]),
    )


def run_ort(path, x: np.ndarray) -> np.ndarray:
    """onnxruntime's output of the graph in ``path`` on ``x`` (its own input name and dtype)."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    dtype = np.float64 if inp.type == "tensor(double)" else np.float32
    return sess.run(None, {inp.name: x.astype(dtype)})[0].astype(np.float64)


def write_graph(path, nodes, inits, in_dim: int, out_dim: int, dtype=TensorProto.DOUBLE):
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", dtype, ["batch", in_dim])],
        [helper.make_tensor_value_info("y", dtype, ["batch", out_dim])],
        initializer=[numpy_helper.from_array(v, k) for k, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


# -- the round trip --------------------------------------------------------------------------------


def test_round_trip_gives_the_same_network_and_hash(tmp_path):
    net = random_net()
    path = save_onnx(net, tmp_path / "p.onnx")
    back = load_onnx(path)
    assert len(back.weights) == len(net.weights)
    for a, b in zip(net.weights + net.biases, back.weights + back.biases, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)
        assert np.array_equal(a, b)  # float64 initializers: the very same bits
    assert back.sha256() == net.sha256()
    assert back.source == str(path)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["sha256"] == net.sha256()


def test_load_network_and_save_network_choose_by_suffix(tmp_path):
    net = random_net(seed=1)
    onnx_path = save_network(net, tmp_path / "p.onnx")
    npz_path = save_network(net, tmp_path / "p.npz")
    assert onnx.load(str(onnx_path)).graph.node[0].op_type == "Gemm"  # really ONNX
    assert load_network(onnx_path).sha256() == load_network(npz_path).sha256() == net.sha256()
    with pytest.raises(ValueError, match=r"p.onnx: the policy takes 8 inputs .* 12"):
        load_network(onnx_path, input_dim=12)


def test_onnxruntime_computes_what_the_network_computes(tmp_path):
    """float64 in onnxruntime: the same outputs as ReLUNetwork to 1e-9 on random inputs."""
    net = random_net((12, 20, 20, 2), seed=2)
    path = save_onnx(net, tmp_path / "p.onnx")
    x = RNG.normal(scale=3.0, size=(500, 12))
    np.testing.assert_allclose(run_ort(path, x), net(x), rtol=0, atol=1e-9)


# -- other producers' graphs ----------------------------------------------------------------------


@pytest.mark.parametrize("trans_b", [0, 1])
@pytest.mark.parametrize("alpha, beta", [(1.0, 1.0), (0.5, -2.0)])
def test_gemm_attributes_load_as_onnxruntime_runs_them(tmp_path, trans_b, alpha, beta):
    w0, b0 = RNG.normal(size=(6, 8)), RNG.normal(size=6)
    w1, b1 = RNG.normal(size=(2, 6)), RNG.normal(size=(1, 2))  # a (1, N) bias broadcasts
    stored = (lambda w: w) if trans_b else (lambda w: w.T.copy())
    nodes = [
        helper.make_node("Gemm", ["x", "W0", "b0"], ["z0"], name="fc0", transB=trans_b,
                         alpha=alpha, beta=beta),
        helper.make_node("Relu", ["z0"], ["h0"], name="act0"),
        helper.make_node("Gemm", ["h0", "W1", "b1"], ["y"], name="fc1", transB=trans_b),
    ]  # fmt: skip
    path = write_graph(tmp_path / "g.onnx", nodes,
                       {"W0": stored(w0), "b0": b0, "W1": stored(w1), "b1": b1}, 8, 2)  # fmt: skip
    net = load_onnx(path)
    np.testing.assert_allclose(net.weights[0], alpha * w0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(net.biases[0], beta * b0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(net.weights[1], w1)
    x = RNG.normal(size=(200, 8))
    np.testing.assert_allclose(net(x), run_ort(path, x), rtol=0, atol=1e-9)


def test_matmul_add_float32_graph_loads_as_onnxruntime_runs_it(tmp_path):
    """A float32 graph of MatMul + Add (bias on either side of the Add), and a last MatMul
    without bias; weights read as float64, outputs equal to float32 rounding (1e-5)."""
    f = np.float32
    inits = {"A": RNG.normal(size=(8, 5)).astype(f), "a": RNG.normal(size=5).astype(f),
             "B": RNG.normal(size=(5, 4)).astype(f), "c": RNG.normal(size=4).astype(f),
             "C": RNG.normal(size=(4, 2)).astype(f)}  # fmt: skip
    nodes = [
        helper.make_node("MatMul", ["x", "A"], ["m0"], name="mm0"),
        helper.make_node("Add", ["m0", "a"], ["z0"], name="add0"),
        helper.make_node("Relu", ["z0"], ["h0"], name="relu0"),
        helper.make_node("MatMul", ["h0", "B"], ["m1"], name="mm1"),
        helper.make_node("Add", ["c", "m1"], ["z1"], name="add1"),
        helper.make_node("Relu", ["z1"], ["h1"], name="relu1"),
        helper.make_node("MatMul", ["h1", "C"], ["y"], name="mm2"),
    ]
    path = write_graph(tmp_path / "mm.onnx", nodes, inits, 8, 2, dtype=TensorProto.FLOAT)
    net = load_onnx(path)
    assert net.hidden_sizes == [5, 4] and net.output_dim == 2
    np.testing.assert_array_equal(net.weights[0], inits["A"].T.astype(np.float64))
    np.testing.assert_array_equal(net.biases[2], np.zeros(2))
    x = RNG.normal(size=(200, 8))
    np.testing.assert_allclose(net(x), run_ort(path, x), rtol=1e-5, atol=1e-5)


# -- refusals -------------------------------------------------------------------------------------


@pytest.mark.parametrize("op", ["Sigmoid", "Tanh"])
def test_other_operators_are_refused_naming_operator_and_node(tmp_path, op):
    nodes = [
        helper.make_node("Gemm", ["x", "W0", "b0"], ["z0"], name="fc0", transB=1),
        helper.make_node(op, ["z0"], ["h0"], name="squash0"),
        helper.make_node("Gemm", ["h0", "W1", "b1"], ["y"], name="fc1", transB=1),
    ]
    inits = {"W0": RNG.normal(size=(4, 8)), "b0": np.zeros(4),
             "W1": RNG.normal(size=(2, 4)), "b1": np.zeros(2)}  # fmt: skip
    path = write_graph(tmp_path / "bad.onnx", nodes, inits, 8, 2)
    assert run_ort(path, RNG.normal(size=(3, 8))).shape == (3, 2)  # a valid graph, just not ours
    with pytest.raises(ValueError, match=rf"bad.onnx: node 'squash0': unsupported operator {op}"):
        load_network(path)


@pytest.mark.parametrize(
    "case, message",
    [
        ("ends_relu", "ends with a Relu"),
        ("two_linear", "two linear layers without a Relu"),
        ("lone_add", r"node 'add0': unsupported operator Add; .*bias of a MatMul"),
        ("weights_first", "not a chain"),
        ("trans_a", "transA = 1 is not supported"),
    ],
)
def test_graphs_that_are_not_a_relu_chain_are_refused(tmp_path, case, message):
    w, b = RNG.normal(size=(4, 8)), np.zeros(4)
    w2 = RNG.normal(size=(4, 4))
    g = {
        "ends_relu": ([helper.make_node("Gemm", ["x", "W", "b"], ["z"], name="fc", transB=1),
                       helper.make_node("Relu", ["z"], ["y"], name="r")], {"W": w, "b": b}),
        "two_linear": ([helper.make_node("Gemm", ["x", "W", "b"], ["z"], name="fc", transB=1),
                        helper.make_node("Gemm", ["z", "V", "b"], ["y"], name="fc2", transB=1)],
                       {"W": w, "b": b, "V": w2}),
        "lone_add": ([helper.make_node("Add", ["x", "c"], ["z"], name="add0"),
                      helper.make_node("Gemm", ["z", "W", "b"], ["y"], name="fc", transB=1)],
                     {"W": w, "b": b, "c": np.zeros(8)}),
        "weights_first": ([helper.make_node("MatMul", ["M", "x"], ["y"], name="mm")],
                          {"M": RNG.normal(size=(4, 4))}),
        "trans_a": ([helper.make_node("Gemm", ["x", "W", "b"], ["y"], name="fc", transA=1,
                                      transB=1)], {"W": w, "b": b}),
    }[case]  # fmt: skip
    in_dim = 4 if case == "weights_first" else 8
    graph = helper.make_graph(
        g[0], "g",
        [helper.make_tensor_value_info("x", TensorProto.DOUBLE, None)],
        [helper.make_tensor_value_info("y", TensorProto.DOUBLE, None)],
        initializer=[numpy_helper.from_array(v, k) for k, v in g[1].items()],
    )  # fmt: skip
    path = tmp_path / f"{case}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)]), str(path))
    with pytest.raises(ValueError, match=message):
        load_onnx(path, input_dim=in_dim)


def test_not_an_onnx_file(tmp_path):
    path = tmp_path / "junk.onnx"
    path.write_bytes(b"\x00\xffnot a protobuf at all" * 10)
    with pytest.raises(ValueError, match="junk.onnx"):
        load_network(path)


def test_without_the_onnx_package_the_error_names_the_extra(tmp_path, monkeypatch):
    path = save_onnx(random_net(), tmp_path / "p.onnx")
    monkeypatch.setitem(sys.modules, "onnx", None)  # `import onnx` fails as if not installed
    with pytest.raises(MissingExtraError, match=r"pip install 'rebar-env\[onnx\]'"):
        load_network(path)
    rc = main(["export", str(tmp_path / "p.onnx"), "--onnx", str(tmp_path / "out")])
    assert rc == 2


# -- the commands ----------------------------------------------------------------------------------


def _tiny_policy_dir(root, n: int = 3):
    """Small random ReLU policies of circle-swap with ``n`` agents (as in test_run.py)."""
    from training.policies import save_policy

    system = make_scenario("circle-swap", n_agents=n).system
    for a in range(n):
        r = np.random.default_rng(10 + a)
        net = ReLUNetwork(
            (r.normal(0.0, 0.05, (4, system.joint_state_dim)), r.normal(0.0, 0.5, (2, 4))),
            (r.normal(0.0, 1.0, 4), np.zeros(2)),
        )
        save_policy(net, root / f"agent_{a}.npz", scenario="circle-swap", agent=a)
    return system


def test_export_writes_files_that_load_back_equal(tmp_path, capsys):
    from training.policies import load_policy_set, policy_paths

    system = _tiny_policy_dir(tmp_path / "npz")
    rc = main(["export", str(tmp_path / "npz"), "--onnx", str(tmp_path / "onnx")])
    assert rc == 0
    assert "3 policies written" in capsys.readouterr().out
    assert [p.name for p in policy_paths(tmp_path / "onnx", 3)] == [
        "agent_0.onnx", "agent_1.onnx", "agent_2.onnx"]  # fmt: skip
    a = load_policy_set(tmp_path / "npz", system)
    b = load_policy_set(tmp_path / "onnx", system)  # the sidecars are checked against the weights
    assert a.sha256() == b.sha256()
    assert b.metadata[1]["weights"] == "agent_1.onnx" and b.metadata[1]["agent"] == 1
    x = RNG.normal(size=(16, 3, system.joint_state_dim))
    np.testing.assert_array_equal(a(x), b(x))
    for i in range(3):  # and onnxruntime agrees
        np.testing.assert_allclose(run_ort(tmp_path / "onnx" / f"agent_{i}.onnx", x[:, i]),
                                   a.networks[i](x[:, i]), rtol=0, atol=1e-9)  # fmt: skip


def test_verify_with_onnx_policies_gives_the_npz_certificate(tmp_path, capsys):
    _tiny_policy_dir(tmp_path / "npz")
    assert main(["export", str(tmp_path / "npz"), "--onnx", str(tmp_path / "onnx")]) == 0
    certs = {}
    for fmt in ("npz", "onnx"):
        out = tmp_path / f"cert-{fmt}.json"
        files = [str(tmp_path / fmt / f"agent_{a}.{fmt}") for a in range(3)]
        rc = main(["verify", "--scenario", "circle-swap", "--n-agents", "3", "--policies", *files,
                   "--directions", "8", "--backend", "serial", "--no-cache", "--no-progress",
                   "--out", str(out)])  # fmt: skip
        assert rc == 0, capsys.readouterr().err
        certs[fmt] = load_certificate(out)
    a, b = certs["npz"], certs["onnx"]
    assert [p.sha256 for p in a.policies] == [p.sha256 for p in b.policies]
    assert all(str(p.path).endswith(f"agent_{i}.onnx") for i, p in enumerate(b.policies))
    assert a.pairs == b.pairs == [(0, 1), (0, 2), (1, 2)]
    for ea, eb in zip(a.entries, b.entries, strict=True):
        assert ea.agents == eb.agents
        for sa, sb in zip(ea.steps, eb.steps, strict=True):
            assert list(sa.status) == list(sb.status)
            np.testing.assert_array_equal(np.asarray(sa.offsets), np.asarray(sb.offsets))
