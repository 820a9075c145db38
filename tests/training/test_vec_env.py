"""The SB3 VecEnv adapter: API shapes and dtypes, truncation, terminal observations, seeding."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from rebar_env.scenarios import make_scenario
from training.policies import ego_transform
from training.vec_env import RebarVecEnv, make_vec_env


@pytest.fixture()
def crossing():
    return make_scenario("crossing", max_steps=6)


def test_api_shapes_and_dtypes(crossing):
    env = RebarVecEnv(crossing, n_envs=3, seed=0)
    assert isinstance(env, VecEnv) and env.num_envs == 12
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.observation_space.shape == (16,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,) and np.all(env.action_space.high == 1.0)
    obs = env.reset()
    assert obs.shape == (12, 16) and obs.dtype == np.float32
    assert np.all(obs >= env.observation_space.low) and np.all(obs <= env.observation_space.high)
    env.step_async(np.zeros((12, 2), dtype=np.float32))
    obs, rew, done, infos = env.step_wait()
    assert obs.shape == (12, 16) and obs.dtype == np.float32
    assert rew.shape == (12,) and rew.dtype == np.float32
    assert done.shape == (12,) and done.dtype == np.bool_
    assert isinstance(infos, list) and len(infos) == 12 and all(isinstance(i, dict) for i in infos)
    assert env.seed(5) == list(range(5, 17))
    assert env.env_is_wrapped(gym.Wrapper) == [False] * 12
    assert env.get_attr("max_steps") == [6] * 12
    assert env.get_attr("n_agents", indices=[0, 1]) == [4, 4]
    env.set_attr("max_steps", 7)
    assert env.get_attr("max_steps", indices=3) == [7]
    with pytest.raises(ValueError, match=r"actions: expected shape \(12, 2\)"):
        env.step_async(np.zeros((3, 2)))
    env.close()


def test_slot_observations_are_ego_views(crossing):
    env = RebarVecEnv(crossing, n_envs=2, seed=1)
    obs = env.reset()
    core_obs = env.core.observations
    for e in range(2):
        for i in range(4):
            m, o = ego_transform(crossing.goals, i)
            np.testing.assert_allclose(obs[e * 4 + i], m @ core_obs[e, i] + o, atol=1e-5)
    raw = RebarVecEnv(crossing, n_envs=2, seed=1, ego=False).reset()
    np.testing.assert_array_equal(raw.reshape(2, 4, 16), core_obs)


def test_truncation_and_terminal_observation(crossing):
    env = RebarVecEnv(crossing, n_envs=2, seed=0)
    env.reset()
    zero = np.zeros((8, 2), dtype=np.float32)
    for _ in range(5):
        env.step_async(zero)
        last_obs, _, done, infos = env.step_wait()
        assert not done.any()
        assert all("terminal_observation" not in i for i in infos)
    before_reset = env._views(env.core.observations)  # noqa: SLF001
    env.step_async(zero)
    obs, _, done, infos = env.step_wait()
    assert done.all()
    for s, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        term = info["terminal_observation"]
        assert term.shape == (16,) and term.dtype == np.float32
        assert not np.array_equal(term, obs[s])  # auto-reset: obs is the next episode's
    assert np.all(env.core.steps == 0)
    # standing still, the last observation before the reset is the previous one up to noise
    # (eps = 0.1 per position; an ego relative position p_j - p_i differs by at most 4 eps)
    terms = np.stack([i["terminal_observation"] for i in infos])
    np.testing.assert_allclose(terms, before_reset, atol=0.4 + 1e-5)
    assert np.allclose(terms[:, 2:4], 0.0)


def test_terminal_observation_is_the_last_obs_before_reset():
    # single integrator, no noise: the terminal observation is known exactly
    s = make_scenario("rvo-pair-si", eps=0.0, max_steps=3, start_jitter=0.0)
    env = RebarVecEnv(s, n_envs=1, seed=0, ego=False)
    env.reset()
    act = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    for _ in range(2):
        env.step_async(act)
        env.step_wait()
    env.step_async(act)
    obs, _, done, infos = env.step_wait()
    assert done.tolist() == [True, True]
    expected = np.array([4.0, 5.0, 1.0, 0.0, 5.0, 4.0, 0.0, 1.0], dtype=np.float32)
    for info in infos:
        np.testing.assert_allclose(info["terminal_observation"], expected, atol=1e-6)
        assert info["TimeLimit.truncated"] is True
    np.testing.assert_allclose(obs[0], [1, 5, 0, 0, 5, 1, 0, 0], atol=1e-6)


def test_termination_is_not_truncation():
    s = make_scenario("rvo-pair-si", eps=0.0, start_jitter=0.0, goal_radius=0.5)
    env = RebarVecEnv(s, n_envs=1, seed=0, ego=False)
    env.reset()
    act = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    for step in range(1, 9):
        env.step_async(act)
        _, _, done, infos = env.step_wait()
        if step < 8:
            assert not done.any()
    assert done.all()  # both at their goals after 8 steps: terminated
    assert all(i["TimeLimit.truncated"] is False for i in infos)
    assert all(i["goal_reached"] for i in infos)


def test_seeding_is_reproducible(crossing):
    a, b = RebarVecEnv(crossing, 2), RebarVecEnv(crossing, 2)
    a.seed(3)
    b.seed(3)
    np.testing.assert_array_equal(a.reset(), b.reset())
    act = np.random.default_rng(0).uniform(-1, 1, (8, 2)).astype(np.float32)
    for env in (a, b):
        env.step_async(act)
    np.testing.assert_array_equal(a.step_wait()[0], b.step_wait()[0])
    c = RebarVecEnv(crossing, 2)
    c.seed(4)
    assert not np.array_equal(c.reset(), RebarVecEnv(crossing, 2, seed=3).reset())


def test_vec_monitor_reports_episodes(crossing):
    env = make_vec_env(crossing, n_envs=2, seed=0)
    assert isinstance(env, VecMonitor)
    env.reset()
    for _ in range(6):
        _, _, done, infos = env.step(np.zeros((8, 2), dtype=np.float32))
    assert done.all()
    assert all(i["episode"]["l"] == 6 for i in infos)


def test_heterogeneous_limits_are_refused():
    s = make_scenario("rvo-pair-si")
    from rebar_env.scenarios import with_system

    system = type(s.system)(**{**_fields(s.system), "u_high": np.array([[1.0, 1.0], [2, 2]])})
    with pytest.raises(ValueError, match="same control limits"):
        RebarVecEnv(with_system(s, system), 1)


def _fields(system):
    names = ("A", "B", "c", "u_low", "u_high", "x_low", "x_high", "eps", "collision")
    return {n: getattr(system, n) for n in names}
