"""The PettingZoo parallel environment: the official API tests, seeding, infos, bad inputs."""

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

import rebar_env
from rebar_env import SCENARIOS, RebarParallelEnv, make_scenario, parallel_env


@pytest.mark.parametrize("name", SCENARIOS)
def test_parallel_api_test(name):
    env = parallel_env(name)
    parallel_api_test(env, num_cycles=60)
    assert env.possible_agents == [f"agent_{i}" for i in range(env.scenario.n_agents)]


def test_aec_api_test():
    api_test(rebar_env.env("rvo-pair-di"), num_cycles=30)


def test_parallel_seed_test():
    parallel_seed_test(lambda: parallel_env("circle-swap", n_agents=3), num_cycles=50)
    parallel_seed_test(lambda: parallel_env("rvo-pair-si", measurement="independent"))


def test_render_test_through_parallel_to_aec():
    def env_fn(render_mode=None):
        return parallel_to_aec(parallel_env("static-obstacle", render_mode=render_mode))

    render_test(env_fn)


def _rollout(seed, steps=100, name="circle-swap", **kw):
    env = parallel_env(name, max_steps=steps + 10, **kw)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed + 1000)
    traj = [np.stack([obs[a] for a in env.possible_agents])]
    states, rewards = [env.true_state], []
    for _ in range(steps):
        acts = {a: rng.uniform(-1.5, 1.5, size=2) for a in env.agents}
        obs, rew, term, trunc, info = env.step(acts)
        traj.append(np.stack([obs[a] for a in env.possible_agents]))
        states.append(np.stack([info[a]["state"] for a in env.possible_agents]))
        rewards.append([rew[a] for a in env.possible_agents])
        assert env.agents, "the episode ended before 100 steps"
    return np.array(traj), np.array(states), np.array(rewards)


@pytest.mark.parametrize("measurement", ["shared", "independent"])
def test_100_step_determinism(measurement):
    kw = dict(n_agents=5, measurement=measurement)
    a, b = _rollout(3, **kw), _rollout(3, **kw)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = _rollout(4, **kw)
    assert not np.array_equal(a[0][0], c[0][0])  # different start and noise
    assert not np.array_equal(a[1], c[1])


def test_reset_without_seed_continues_the_generator():
    env = parallel_env("rvo-pair-si")
    o1, _ = env.reset(seed=1)
    o2, _ = env.reset()
    o3, _ = env.reset(seed=1)
    np.testing.assert_array_equal(o1["agent_0"], o3["agent_0"])
    assert not np.array_equal(o1["agent_0"], o2["agent_0"])


def test_observations_spaces_and_infos():
    env = parallel_env("circle-swap", n_agents=3, eps=[0.3, 0.3, 0.1, 0.1])
    obs, infos = env.reset(seed=0)
    sp = env.observation_space("agent_1")
    assert sp is env.observation_space("agent_1") and sp.shape == (12,)
    assert env.action_space("agent_2") is env.action_space("agent_2")
    assert env.action_space("agent_0").shape == (2,)
    np.testing.assert_array_equal(env.action_space("agent_0").high, env.system.u_high[0])
    for a in env.possible_agents:
        assert obs[a].dtype == np.float32 and sp.contains(obs[a])
    np.testing.assert_array_equal(obs["agent_0"], obs["agent_2"])  # shared measurement
    truth = env.true_state.reshape(-1)
    assert np.all(np.abs(obs["agent_0"] - truth) <= np.tile([0.3, 0.3, 0.1, 0.1], 3) + 1e-6)
    assert not np.array_equal(obs["agent_0"], truth.astype(np.float32))
    obs, rew, term, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert set(infos["agent_0"]) == {"cost", "state", "goal_reached", "collided", "out_of_domain"}
    np.testing.assert_array_equal(infos["agent_1"]["state"], env.true_state[1])
    np.testing.assert_array_equal(env.state(), env.true_state.reshape(-1))
    assert isinstance(rew["agent_0"], float) and isinstance(term["agent_0"], bool)
    # mutating what we got does not touch the environment
    infos["agent_1"]["state"][:] = 99.0
    obs["agent_0"][:] = 99.0
    assert env.true_state[1, 0] != 99.0 and env.measured_state.max() < 99.0


def test_metadata_is_copied_per_instance():
    e1, e2 = parallel_env("rvo-pair-si"), parallel_env("rvo-pair-si")
    assert e1.metadata is not e2.metadata
    assert e1.metadata["name"] == "rebar_v0" and e1.metadata["render_fps"] > 0
    assert e1.metadata["render_modes"] == ["human", "rgb_array"]
    e1.metadata["render_modes"].append("ansi")
    assert RebarParallelEnv.metadata["render_modes"] == ["human", "rgb_array"]
    assert e2.metadata["render_modes"] == ["human", "rgb_array"]


def test_episode_lasts_max_steps_and_agents_stay_until_the_end():
    env = parallel_env("rvo-pair-si", max_steps=4, collision=3.0, eps=0.0)
    env.reset(seed=0, options={"initial_state": [[5, 5, 0, 0], [5.5, 5, 0, 0]]})
    for k in range(4):
        assert env.agents == env.possible_agents
        _, _, term, trunc, info = env.step({a: np.zeros(2) for a in env.agents})
        assert info["agent_0"]["collided"] and info["agent_0"]["cost"] == 1.0
        assert not term["agent_0"] and trunc["agent_1"] == (k == 3)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_termination_when_all_goals_reached_and_on_collision_option():
    goals = make_scenario("rvo-pair-si").goals
    start = np.concatenate([goals - [[0.8, 0], [0, 0.8]], np.zeros((2, 2))], axis=1)
    env = parallel_env("rvo-pair-si", eps=0.0)
    env.reset(options={"initial_state": start})
    _, _, term, _, info = env.step({"agent_0": [1.0, 0.0], "agent_1": [0.0, 1.0]})
    assert all(term.values()) and info["agent_1"]["goal_reached"] and env.agents == []
    env = parallel_env("rvo-pair-si", eps=0.0, terminate_on_collision=True)
    env.reset(options={"initial_state": [[5, 5, 0, 0], [7.5, 5, 0, 0]]})
    _, _, term, _, _ = env.step({"agent_0": [1.0, 0.0], "agent_1": [-1.0, 0.0]})
    assert all(term.values())


def test_actions_are_clipped_and_out_of_domain_reported():
    env = parallel_env("rvo-pair-si", eps=0.0)
    env.reset(options={"initial_state": [[9.5, 5, 0, 0], [5, 5, 0, 0]]})
    _, _, _, _, info = env.step({"agent_0": [50.0, 0.0], "agent_1": [0.0, -0.5]})
    np.testing.assert_array_equal(env.true_state[:, :2], [[10.5, 5.0], [5.0, 4.5]])
    assert info["agent_0"]["out_of_domain"] and not info["agent_1"]["out_of_domain"]


@pytest.mark.parametrize(
    "actions, match",
    [
        ({"agent_0": [0.0, 0.0]}, "agent_1"),
        ({"agent_0": [0.0, 0.0], "agent_1": [0.0, np.nan]}, "agent_1"),
        ({"agent_0": [np.inf, 0.0], "agent_1": [0.0, 0.0]}, "agent_0"),
        ({"agent_0": [0.0, 0.0, 0.0], "agent_1": [0.0, 0.0]}, "agent_0"),
        ({"agent_0": [0.0, 0.0], "agent_1": "left"}, "agent_1"),
        ({"agent_0": [0.0, 0.0], "agent_1": [0.0, 0.0], "agent_7": [0.0, 0.0]}, "agent_7"),
        ([[0.0, 0.0], [0.0, 0.0]], "dict"),
    ],
)
def test_bad_actions_name_the_agent(actions, match):
    env = parallel_env("rvo-pair-si")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"measurement": "psychic"}, "measurement"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"max_steps": 0}, "max_steps"),
        ({"wobble": 2}, "override"),
        ({"scenario": "nowhere"}, "scenario"),
        ({"rewards": {"collision_penalty": -1}}, "collision_penalty"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        parallel_env(**kwargs)


def test_bad_initial_state_option():
    env = parallel_env("rvo-pair-si")
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(options={"initial_state": np.zeros((3, 4))})


def test_scenario_instance_and_measurement_option():
    sc = make_scenario("crossing", n_agents=3)
    env = parallel_env(sc, measurement="independent")
    assert env.system.measurement == "independent" and sc.system.measurement == "shared"
    obs, _ = env.reset(seed=0)
    assert not np.array_equal(obs["agent_0"], obs["agent_1"])
    with pytest.raises(ValueError, match="overrides"):
        parallel_env(sc, n_agents=4)


def test_registries_and_factories():
    assert set(rebar_env.ENV_IDS) == set(SCENARIOS)
    assert rebar_env.ENV_IDS["rvo-pair-si"] == "rebar/RvoPairSI-v0"
    if not hasattr(pettingzoo, "register"):  # PettingZoo < 1.28 (AgileRL's pin)
        pytest.skip(f"PettingZoo {pettingzoo.__version__} has no registry")
    for eid in rebar_env.ENVIRONMENTS:
        assert eid in pettingzoo.parallel_registry and eid in pettingzoo.aec_registry
    env = pettingzoo.make("parallel", "rebar/CircleSwap-v0", n_agents=6)
    assert isinstance(env, RebarParallelEnv) and env.scenario.n_agents == 6
    env = pettingzoo.make("parallel", "rebar/RvoPairDI-v0", max_cycles=7)
    assert env.max_steps == 7
    aec = pettingzoo.make("aec", "rebar/Crossing-v0")
    aec.reset(seed=0)
    assert aec.agent_selection == "agent_0"
    env = rebar_env.ENVIRONMENTS["rebar/VectorField10-v0"]()
    assert env.scenario.name == "vector-field-10"
    assert rebar_env.env_fn is rebar_env.parallel_env and rebar_env.raw_env is RebarParallelEnv


@pytest.mark.parametrize(
    "control",
    [1 + 2j, np.array([1 + 1j, 0.0]), ["1.5", "2"], "12", [10**400, 0], None, {"a": 1},
     [object(), 1.0], [[1.0, 2.0]], [np.nan, 0.0]],
)  # fmt: skip
def test_non_real_actions_are_refused_naming_the_agent(control):
    """Complex (the imaginary part would be dropped), strings (parsed), huge ints (an
    OverflowError in the step), objects, wrong shapes, NaN: one ValueError naming the agent."""
    env = parallel_env("rvo-pair-si")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\['agent_0'\]"):
        env.step({"agent_0": control, "agent_1": np.zeros(2)})
    from rebar_env import BatchedCore

    core = BatchedCore(make_scenario("rvo-pair-si"), batch_size=1)
    core.reset(0)
    if isinstance(control, complex | str):
        with pytest.raises(ValueError, match="actions: controls must be real numbers"):
            core.step(np.full((1, 2, 2), control))
