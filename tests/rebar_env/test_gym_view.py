"""The Gymnasium single-agent view: check_env, registration, joint action and summed reward."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rebar_env
from rebar_env import RebarGymEnv, parallel_env


@pytest.mark.parametrize("eid", ["rebar/RvoPairSI-v0", "rebar/CircleSwap-v0"])
def test_check_env(eid):
    env = gymnasium.make(eid, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)


def test_generic_id_with_scenario_kwarg():
    env = gymnasium.make("rebar/Rebar-v0", scenario="crossing", n_agents=5)
    obs, info = env.reset(seed=0)
    assert obs.shape == (20,) and env.action_space.shape == (10,)
    assert info["state"].shape == (5, 4)
    assert all(eid in gymnasium.registry for eid in rebar_env.ENV_IDS.values())


def test_matches_the_parallel_env_and_sums_rewards():
    g = RebarGymEnv("rvo-pair-di")
    p = parallel_env("rvo-pair-di")
    og, _ = g.reset(seed=5)
    op, _ = p.reset(seed=5)
    np.testing.assert_array_equal(og, op["agent_0"])
    rng = np.random.default_rng(0)
    for _ in range(10):
        u = rng.uniform(-2, 2, size=4)
        og, rg, tg, trg, info = g.step(u)
        op, rp, tp, trp, _ = p.step({"agent_0": u[:2], "agent_1": u[2:]})
        np.testing.assert_array_equal(og, op["agent_1"])
        assert rg == pytest.approx(rp["agent_0"] + rp["agent_1"])
        assert tg == tp["agent_0"] and trg == trp["agent_0"]
        assert info["cost"] == float(info["collided"].any())


def test_bad_inputs():
    g = RebarGymEnv("rvo-pair-si")
    g.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        g.step(np.zeros(3))
    with pytest.raises(ValueError, match="agent_1"):
        g.step(np.array([0.0, 0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="measurement"):
        RebarGymEnv("rvo-pair-si", measurement="independent")
