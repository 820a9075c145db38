"""Policy format: torch <-> npz, JSON sidecars, policy sets, reference policies, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from rebar_env.scenarios import make_scenario
from shield.network import ReLUNetwork, load_network
from training.policies import (
    PolicySet,
    ego_transform,
    fold_input_affine,
    load_policy,
    load_policy_set,
    make_mlp,
    module_to_network,
    network_to_module,
    policy_paths,
    save_policy,
)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
REFERENCE = SHARED / "reference" / "rebar-policies"


@pytest.fixture(scope="module")
def pair():
    return make_scenario("rvo-pair-si")


def _random_module(seed: int, hidden=(10, 10), dtype=torch.float64) -> nn.Sequential:
    torch.manual_seed(seed)
    return make_mlp(8, hidden, 2, dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_npz_matches_torch(tmp_path, pair, dtype):
    module = _random_module(0, dtype=dtype)
    save_policy(module, tmp_path / "agent_0.npz", agent=0)
    net, meta = load_policy(tmp_path / "agent_0.npz", input_dim=8)
    y = np.random.default_rng(0).uniform(0, 10, size=(500, 8))
    with torch.no_grad():
        ref = module(torch.as_tensor(y, dtype=dtype)).double().numpy()
    np.testing.assert_allclose(net(y), ref, atol=1e-6, rtol=0)
    assert meta["sha256"] == net.sha256() and meta["architecture"]["hidden_sizes"] == [10, 10]
    assert meta["architecture"]["activation"] == "relu" and meta["agent"] == 0
    back = network_to_module(net)
    with torch.no_grad():
        np.testing.assert_allclose(back(torch.as_tensor(y)).numpy(), net(y), atol=1e-12)


def test_policy_set_clips_and_matches_agent_policies(tmp_path, pair):
    for i in range(2):
        save_policy(_random_module(i), tmp_path / f"agent_{i}.npz")
    ps = load_policy_set(tmp_path, pair.system)
    y = np.random.default_rng(1).uniform(-20, 20, size=(300, 2, 8))
    u = ps(y)
    assert u.shape == (300, 2, 2)
    assert np.all(u <= 1.0) and np.all(u >= -1.0)
    for i in range(2):
        raw = load_network(tmp_path / f"agent_{i}.npz")(y[:, i])
        np.testing.assert_allclose(u[:, i], np.clip(raw, -1, 1), atol=1e-12)
        np.testing.assert_allclose(ps.agent_policy(i)(y[:, i]), u[:, i], atol=1e-12)
    assert np.any(np.abs(raw) > 1.0)  # the clip did something
    assert ps(y[0]).shape == (2, 2)


def test_fold_and_ego_transform_are_exact():
    goals = np.array([[1.0, 2.0], [3.0, -1.0], [0.5, 0.5]])
    torch.manual_seed(3)
    net = module_to_network(make_mlp(12, [7], 2))
    y = np.random.default_rng(2).normal(size=(50, 12))
    for i in range(3):
        m, o = ego_transform(goals, i)
        z = y @ m.T + o
        assert np.allclose(z[:, :2], y[:, 4 * i : 4 * i + 2] - goals[i])
        np.testing.assert_allclose(fold_input_affine(net, m, o)(y), net(z), atol=1e-12)


def test_module_to_network_rejects_non_relu():
    bad = nn.Sequential(nn.Linear(8, 4), nn.Tanh(), nn.Linear(4, 2))
    with pytest.raises(ValueError, match="Tanh"):
        module_to_network(bad)
    with pytest.raises(ValueError, match="without a ReLU"):
        module_to_network(nn.Sequential(nn.Linear(8, 4), nn.Linear(4, 2)))
    with pytest.raises(ValueError, match="ends with a ReLU"):
        module_to_network(nn.Sequential(nn.Linear(8, 4), nn.ReLU()))


def test_bad_policy_files(tmp_path, pair):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_policy(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError, match="policy directory not found"):
        load_policy_set(tmp_path / "nodir", pair.system)
    net = module_to_network(_random_module(0))
    d = tmp_path / "extra"
    d.mkdir()
    np.savez(d / "agent_0.npz", **net.arrays(), act=np.array([1.0]))
    with pytest.raises(ValueError, match=r"agent_0.npz: unexpected array 'act'"):
        load_policy(d / "agent_0.npz")
    # wrong input size for the scenario
    d = tmp_path / "wide"
    torch.manual_seed(0)
    for i in range(2):
        save_policy(make_mlp(12, [5], 2), d / f"agent_{i}.npz")
    with pytest.raises(ValueError, match=r"agent_0.npz: the policy takes 12 inputs .* 8"):
        load_policy_set(d, pair.system)
    # a sidecar that says tanh, or whose hash no longer matches
    d = tmp_path / "side"
    save_policy(net, d / "agent_0.npz")
    side = d / "agent_0.json"
    meta = json.loads(side.read_text())
    side.write_text(json.dumps({**meta, "architecture": {"activation": "tanh"}}))
    with pytest.raises(ValueError, match="agent_0.json: activation 'tanh'"):
        load_policy(d / "agent_0.npz")
    side.write_text(json.dumps({**meta, "sha256": "0" * 64}))
    with pytest.raises(ValueError, match="sha256 does not match"):
        load_policy(d / "agent_0.npz")
    # a missing agent, and more agents than the scenario has
    with pytest.raises(FileNotFoundError, match="missing agent_1.npz"):
        load_policy_set(d, pair.system)
    save_policy(net, d / "agent_1.npz")
    save_policy(net, d / "agent_2.npz")
    with pytest.raises(ValueError, match=r"agents \[2\]"):
        load_policy_set(d, pair.system)
    with pytest.raises(ValueError, match="must end in .npz"):
        save_policy(net, d / "agent_0.pt")


def test_paper_layout_epochs(tmp_path, pair):
    nets = [module_to_network(_random_module(s)) for s in range(4)]
    for k, ep, net in ((1, 0, nets[0]), (2, 0, nets[1]), (1, 5, nets[2]), (2, 5, nets[3])):
        np.savez(tmp_path / f"avoid_agent_{k}_{ep}.npz", **net.arrays())
    latest = policy_paths(tmp_path, 2)
    assert [p.name for p in latest] == ["avoid_agent_1_5.npz", "avoid_agent_2_5.npz"]
    first = load_policy_set(tmp_path, pair.system, epoch=0)
    assert first.sha256() == [nets[0].sha256(), nets[1].sha256()]
    with pytest.raises(FileNotFoundError, match="no epoch 3"):
        policy_paths(tmp_path, 2, epoch=3)


@pytest.mark.skipif(not REFERENCE.is_dir(), reason=f"shared reference policies absent: {REFERENCE}")
@pytest.mark.parametrize(
    "folder, scenario",
    [
        ("single_integrator", "rvo-pair-si"),
        ("double_integrator", "rvo-pair-di"),
        ("potential_field_10_agent_20", "vector-field-10"),
    ],
)
def test_reference_policies_load_and_run(folder, scenario):
    s = make_scenario(scenario)
    ps = load_policy_set(REFERENCE / folder, s.system)
    assert isinstance(ps, PolicySet) and ps.n_agents == s.n_agents
    assert all(isinstance(n, ReLUNetwork) for n in ps.networks)
    y = np.random.default_rng(0).uniform(s.system.x_low, s.system.x_high, (64, s.n_agents, 4))
    obs = np.broadcast_to(y.reshape(64, 1, -1), (64, s.n_agents, s.system.joint_state_dim))
    u = ps(obs)
    assert u.shape == (64, s.n_agents, 2) and np.all(np.isfinite(u))
    assert np.all(u <= s.system.u_high + 1e-12) and np.all(u >= s.system.u_low - 1e-12)
    assert np.std(u) > 0.05  # not a constant function
