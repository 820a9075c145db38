"""The MILP's network outputs equal the numpy and torch forward passes at fixed inputs."""

from __future__ import annotations

import highspy
import numpy as np
import pytest
import torch

from rebar_env.scenarios import make_scenario
from shield.highs import new_highs
from shield.network import ReLUNetwork
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import interval_pair_bounds, tighten_bounds

from .conftest import reference_case


def torch_policy(net: ReLUNetwork) -> torch.nn.Sequential:
    """The same weights as a ``torch.nn.Sequential`` of Linear/ReLU (float64)."""
    layers: list[torch.nn.Module] = []
    for k, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        lin = torch.nn.Linear(W.shape[1], W.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(W))
            lin.bias.copy_(torch.from_numpy(b))
        layers.append(lin)
        if k < len(net.weights) - 1:
            layers.append(torch.nn.ReLU())
    return torch.nn.Sequential(*layers)


def _random_nets(rng, n_in, n=2):
    nets = []
    for _ in range(n):
        sizes = (n_in, 12, 9, 2)
        ws = [rng.normal(size=(o, i)) * 0.7 for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
        bs = [rng.normal(size=o) for o in sizes[1:]]
        nets.append(ReLUNetwork(tuple(ws), tuple(bs)))
    return nets


def _check_fixed_inputs(system, nets, rng, trials=12, bounds=None):
    bounds = bounds or interval_pair_bounds(system, nets, 0, 1)
    model = PairModel(system, nets, 0, 1, None, bounds)
    h = new_highs(mip_rel_gap=1e-9)
    model.attach(h)
    torch_nets = [torch_policy(n) for n in nets]
    lo, hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
    for _ in range(trials):
        # the measured states must be eps-close to one true state: fix s, draw y around it
        s = rng.uniform(lo, hi)
        eps = system.eps.reshape(-1)
        ys = [np.clip(s + rng.uniform(-1, 1, size=s.shape) * eps, lo, hi) for _ in model.y]
        for cols, y in zip(model.y, ys, strict=True):
            h.changeColsBounds(len(cols), cols.astype(np.int32), y, y)
        h.changeColsCost(4, model.objective_columns().astype(np.int32), rng.normal(size=4))
        h.run()
        assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
        x = np.asarray(h.getSolution().col_value)
        for slot, agent in enumerate((0, 1)):
            y = ys[min(slot, len(ys) - 1)]
            raw = nets[agent](y)
            raw_t = torch_nets[agent](torch.from_numpy(y)).detach().numpy()
            np.testing.assert_allclose(raw, raw_t, atol=1e-12)
            np.testing.assert_allclose(x[model.nets[agent].v], raw, atol=1e-6)
            u = np.clip(raw, system.u_low[agent], system.u_high[agent])
            np.testing.assert_allclose(x[model.nets[agent].u], u, atol=1e-6)
            # the next state follows the exact dynamics of the TRUE state s (not y)
            s_a = x[model.s][agent * 4 : agent * 4 + 4]
            nxt = system.A[agent] @ s_a + system.B[agent] @ u + system.c[agent]
            np.testing.assert_allclose(x[model.next[agent]], nxt, atol=1e-6)


@pytest.mark.parametrize("measurement", ["shared", "independent"])
def test_encoding_random_networks(measurement):
    rng = np.random.default_rng(1)
    system = make_scenario("rvo-pair-di", measurement=measurement).system
    _check_fixed_inputs(system, _random_nets(rng, system.joint_state_dim), rng)


def test_encoding_reference_policies(reference):
    rng = np.random.default_rng(2)
    system, nets, _, _ = reference_case(reference, "single_integrator_epoch19")
    _check_fixed_inputs(system, nets, rng)


def test_encoding_with_obbt_bounds_without_target():
    """OBBT without a target must keep every reachable activation (bounds stay valid)."""
    rng = np.random.default_rng(3)
    system = make_scenario("rvo-pair-si").system
    nets = _random_nets(rng, system.joint_state_dim)
    bounds, report = tighten_bounds(system, nets, 0, 1, None)
    assert report.lps > 0 and not report.infeasible
    _check_fixed_inputs(system, nets, rng, bounds=bounds)
