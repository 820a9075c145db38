"""PPO end to end on crossing; the exported actor is SB3's deterministic action; warm start."""

from __future__ import annotations

import json
import tempfile

import numpy as np
import pytest
import torch

from rebar_env.scenarios import make_scenario
from training.bc import BCConfig, train_bc
from training.datasets import collect_uniform
from training.policies import load_policy_set
from training.rl import RLConfig, actor_network, export_actor, make_ppo, train_rl, warm_start_actor


@pytest.fixture(scope="module")
def crossing():
    return make_scenario("crossing")


def _deterministic_unclipped(model, obs):
    with torch.no_grad():
        return model.policy._predict(torch.as_tensor(obs), deterministic=True).numpy()


def test_ppo_runs_and_exports_a_policy_that_loads(crossing, tmp_path, monkeypatch):
    temp = tmp_path / "temp"  # SB3's default logger would make an SB3-<date> folder here
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    cfg = RLConfig(total_timesteps=4096, n_envs=4, n_steps=128, progress=False)
    model, policies, summary = train_rl(crossing, cfg, tmp_path)
    assert list(temp.glob("SB3-*")) == []
    assert model.num_timesteps >= 4096
    assert summary["recent_episode_length"] is not None
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["total_timesteps"] == model.num_timesteps
    loaded = load_policy_set(tmp_path, crossing.system)
    assert loaded.sha256() == policies.sha256() == saved["sha256"]
    assert [n.hidden_sizes for n in loaded.networks] == [[20, 20]] * 4
    # the exported per-agent network of the joint state == SB3's deterministic action
    env = model.get_env()
    obs = env.reset()
    core_obs = env.venv.core.observations  # (B, N, D), what agent i measured
    raw = np.stack([loaded.networks[i](core_obs[:, i]) for i in range(4)], 1).reshape(-1, 2)
    np.testing.assert_allclose(raw, _deterministic_unclipped(model, obs), atol=1e-5)
    clipped, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(loaded(core_obs).reshape(-1, 2), clipped, atol=1e-5)
    assert (tmp_path / "model.zip").is_file()


def test_actor_uses_relu_and_warm_start_copies_bc(crossing):
    data = collect_uniform(crossing, "rvo", 3000, seed=0, progress=False)
    bc = train_bc(crossing, data, BCConfig(hidden_sizes=[20, 20], epochs=2, progress=False))
    model = make_ppo(crossing, RLConfig(n_envs=2, n_steps=16, batch_size=32, progress=False))
    acts = [type(m).__name__ for m in model.policy.mlp_extractor.policy_net]
    assert acts == ["Linear", "ReLU", "Linear", "ReLU"]
    before = actor_network(model).sha256()
    warm_start_actor(model, bc.policies, crossing)
    assert actor_network(model).sha256() != before
    exported = export_actor(model, crossing)
    obs = np.random.default_rng(0).uniform(-6, 6, (100, 16))
    # agent 0's exported network is (up to float32) the BC network it was seeded with
    np.testing.assert_allclose(
        exported.networks[0](obs), bc.policies.networks[0](obs), atol=1e-3, rtol=1e-4
    )
    with pytest.raises(ValueError, match="hidden sizes"):
        small = train_bc(crossing, data, BCConfig(hidden_sizes=[5], epochs=1, progress=False))
        warm_start_actor(model, small.policies, crossing)
