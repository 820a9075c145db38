"""Scripted experts: closed-loop behaviour (goals, collisions, the obstacle), API and contracts.

The closed loop is written here from the system description alone (true state, one shared noisy
measurement per step, ``system.step``), so these tests do not depend on the environment.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rebar_env.experts import EXPERTS, RVOExpert, VectorFieldExpert, make_expert, vector_field
from rebar_env.scenarios import Scenario, make_scenario
from rebar_env.system import MultiAgentSystem, double_integrator, single_integrator


def rollout(scenario: Scenario, expert, seeds, steps: int | None = None):
    """Run one seeded episode per seed, batched; returns the true states ``(T+1, S, N, 4)``."""
    system = scenario.system
    rngs = [np.random.default_rng(s) for s in seeds]
    x = np.stack([scenario.sample_initial_states(r) for r in rngs])
    traj = [x]
    n = scenario.n_agents
    for _ in range(steps or scenario.max_steps):
        y = np.stack([system.measure(x[k], r) for k, r in enumerate(rngs)])  # shared measurement
        obs = np.repeat(y.reshape(len(rngs), 1, -1), n, axis=1)
        x = system.step(x, expert(obs))
        traj.append(x)
    return np.stack(traj)


def collided(scenario: Scenario, traj) -> np.ndarray:
    """Per episode: whether any pair collided at any step."""
    return scenario.system.in_collision(traj).any(axis=(0, -1))


def goal_distance(scenario: Scenario, traj) -> np.ndarray:
    """L2 distance of every agent to its goal, ``(T+1, S, N)``."""
    return np.linalg.norm(traj[..., :2] - scenario.goals, axis=-1)


def random_obs(scenario: Scenario, rng, batch: int) -> np.ndarray:
    """Observations ``(B, N, D)`` drawn uniformly in the domain X (one per agent, all differ)."""
    sys = scenario.system
    x = rng.uniform(sys.x_low, sys.x_high, size=(batch, scenario.n_agents, scenario.n_agents, 4))
    return x.reshape(batch, scenario.n_agents, -1)


# -- closed loop --
@pytest.mark.parametrize(
    ("name", "overrides"),
    [("rvo-pair-si", {}), ("rvo-pair-di", {}), ("circle-swap", {"n_agents": 8})],
)
def test_rvo_reaches_goals_without_collisions(name, overrides):
    scenario = make_scenario(name, **overrides)
    expert = make_expert("rvo", scenario)
    seeds = range(8)
    traj = rollout(scenario, expert, seeds)
    assert not collided(scenario, traj).any(), "RVO agents collided"
    dist = goal_distance(scenario, traj)
    # every agent is at its goal at the end (it stops there, not just passes through)
    assert np.all(dist[-1] <= scenario.goal_radius), dist[-1].max()
    # and all agents are there at the same step well before the end of the episode
    all_there = np.all(dist <= scenario.goal_radius, axis=-1)  # (T+1, S)
    first = np.argmax(all_there, axis=0)
    assert np.all(all_there.any(axis=0)) and np.all(first < scenario.max_steps)
    assert np.all(scenario.system.in_domain(traj, tol=1e-9)), "RVO left the domain"


def test_rvo_pair_has_to_avoid():
    """Straight lines to the goals would collide: the RVO pair must deviate from them."""
    scenario = make_scenario("rvo-pair-si", start_jitter=0.0, eps=0.0)
    traj = rollout(scenario, make_expert("rvo", scenario), [0])
    straight = scenario.start_positions + np.linspace(0, 1, 9)[:, None, None] * (
        scenario.goals - scenario.start_positions
    )
    assert scenario.system.in_collision(
        np.concatenate([straight, np.zeros_like(straight)], -1)
    ).any()
    assert not collided(scenario, traj).any()
    off_line = np.abs(traj[:, 0, 0, 1] - 5.0).max()  # agent 0's straight line is y = 5
    off_line = max(off_line, np.abs(traj[:, 0, 1, 0] - 5.0).max())  # agent 1's is x = 5
    assert off_line > 0.5


def test_rvo_stops_at_goal_without_neighbours_in_the_way():
    scenario = make_scenario("rvo-pair-di", start_jitter=0.0, eps=0.0)
    traj = rollout(scenario, make_expert("rvo", scenario), [0], steps=60)
    assert goal_distance(scenario, traj)[-10:].max() < 0.05
    assert np.abs(traj[-1, 0, :, 2:]).max() < 0.05  # at rest


def test_vector_field_steers_around_the_origin():
    scenario = make_scenario("static-obstacle", start_jitter=0.0, eps=0.0)
    expert = make_expert("vector_field", scenario)
    policy = expert.agent_policy(0)
    for y0 in (0.3, -0.3):
        x = np.zeros(scenario.system.joint_state_dim)
        x[:2] = (-8.0, y0)
        xs = [x[:2].copy()]
        for _ in range(25):
            u = policy(x)
            x[:2] = x[:2] + u
            xs.append(x[:2].copy())
        xs = np.array(xs)
        assert np.all(np.abs(xs).max(axis=1) > 1.0), "entered the radius-1 box at the origin"
        assert xs[-1, 0] > 0.0
        assert np.all(np.sign(xs[:, 1]) == np.sign(y0)), "changed sides"


def test_vector_field_scenarios_start_apart_and_follow_the_field():
    for name in ("vector-field-10", "static-obstacle"):
        scenario = make_scenario(name)
        expert = make_expert(scenario.expert, scenario)
        traj = rollout(scenario, expert, range(10))
        assert not scenario.system.in_collision(traj[0]).any(), f"{name}: starts in collision"
        assert np.all(scenario.system.in_domain(traj, tol=1e-9)), f"{name}: left the domain"
        assert np.mean(collided(scenario, traj)) <= 0.2, f"{name}: collides in most episodes"
        reached = goal_distance(scenario, traj)[-1] <= scenario.goal_radius
        assert reached.mean() >= 0.9, f"{name}: the goals are not where the field goes"


def test_static_agent_is_not_hit_by_the_field():
    scenario = make_scenario("static-obstacle")
    traj = rollout(scenario, make_expert("vector_field", scenario), range(10))
    np.testing.assert_array_equal(traj[:, :, 1, :2], 0.0)  # agent 1 never moves
    assert not collided(scenario, traj).any()


# -- the field itself --
def test_vector_field_formula_and_guard():
    p = np.array([[-8.0, 0.3], [2.0, -1.0], [0.0, 0.0], [1e-9, 0.0], [-3000.0, 5.0]])
    u = vector_field(p)
    x, y = p[:2, 0], p[:2, 1]
    s = np.exp(-(0.5 * x + 2.0))
    want = np.stack(
        [
            np.clip(1 + 2 * x / (x**2 + y**2), -1, 1),
            np.clip(y / (x**2 + y**2) + np.sign(y) * 2 * s / (1 + s) ** 2, -1, 1),
        ],
        axis=1,
    )
    np.testing.assert_allclose(u[:2], want, rtol=1e-12)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)


def test_vector_field_is_shifted_to_the_obstacle():
    base = make_scenario("static-obstacle")
    moved = dataclasses.replace(base, obstacle=(2.0, -1.0))
    rng = np.random.default_rng(0)
    obs = random_obs(base, rng, 16)
    shifted = obs.copy()
    shifted[..., 0::4] += 2.0
    shifted[..., 1::4] -= 1.0
    shifted = np.clip(shifted, -10.0, 10.0)
    keep = np.all(np.abs(obs[..., :2]) < 7.0, axis=-1)
    np.testing.assert_allclose(
        make_expert("vector_field", moved)(shifted)[keep, 0],
        make_expert("vector_field", base)(obs)[keep, 0],
        atol=1e-12,
    )


# -- API contracts --
def _scenarios():
    return [
        make_scenario("rvo-pair-si"),
        make_scenario("rvo-pair-di"),
        make_scenario("circle-swap", n_agents=5),
        make_scenario("vector-field-10"),
        make_scenario("static-obstacle"),
    ]


@pytest.mark.parametrize("name", EXPERTS)
def test_outputs_within_limits_batch_matches_single_and_deterministic(name):
    rng = np.random.default_rng(1)
    for scenario in _scenarios():
        expert = make_expert(name, scenario)
        obs = random_obs(scenario, rng, 24)
        u = expert(obs)
        assert u.shape == (24, scenario.n_agents, 2)
        sys = scenario.system
        assert np.all(u >= sys.u_low - 1e-12) and np.all(u <= sys.u_high + 1e-12)
        np.testing.assert_array_equal(expert(obs), u)  # deterministic
        np.testing.assert_array_equal(make_expert(name, scenario)(obs), u)  # no hidden state
        for b in (0, 7, 23):
            np.testing.assert_allclose(expert(obs[b]), u[b], atol=1e-12)
        for i in range(scenario.n_agents):
            policy = expert.agent_policy(i)
            np.testing.assert_allclose(policy(obs[:, i]), u[:, i], atol=1e-12)
            np.testing.assert_allclose(policy(obs[3, i]), u[3, i], atol=1e-12)


def test_large_batch_is_chunked_consistently():
    scenario = make_scenario("circle-swap", n_agents=8)
    expert = make_expert("rvo", scenario)
    obs = random_obs(scenario, np.random.default_rng(2), 300)
    u = expert(obs)
    np.testing.assert_allclose(u[::37], expert(obs[::37]), atol=1e-12)


def test_static_agents_get_zero():
    for name in EXPERTS:
        scenario = make_scenario("static-obstacle")
        u = make_expert(name, scenario)(random_obs(scenario, np.random.default_rng(3), 32))
        np.testing.assert_array_equal(u[:, 1], 0.0)
        assert np.abs(u[:, 0]).max() > 0.0


def test_rvo_double_integrator_keeps_velocity_in_domain():
    scenario = make_scenario("circle-swap", n_agents=4)
    expert = make_expert("rvo", scenario)
    sys = scenario.system
    rng = np.random.default_rng(4)
    x = rng.uniform(sys.x_low, sys.x_high, size=(200, 4, 4))
    obs = np.repeat(x.reshape(200, 1, -1), 4, axis=1)  # exact measurements
    nxt = sys.step(x, expert(obs))
    assert np.all(nxt[..., 2:] >= sys.x_low[:, 2:] - 1e-9)
    assert np.all(nxt[..., 2:] <= sys.x_high[:, 2:] + 1e-9)


def test_integrator_detection_from_matrices():
    di = make_expert("rvo", make_scenario("rvo-pair-di"))
    si = make_expert("rvo", make_scenario("rvo-pair-si"))
    assert di.integrators.double.all() and not si.integrators.double.any()
    # a single integrator whose matrices say so, under a misleading name
    sys = make_scenario("rvo-pair-si").system
    renamed = dataclasses.replace(sys, dynamics_names=("double_integrator",) * 2)
    scen = dataclasses.replace(make_scenario("rvo-pair-si"), system=renamed)
    assert not RVOExpert(scen).integrators.double.any()


def test_bad_dynamics_raise():
    sys = make_scenario("rvo-pair-si").system
    A = sys.A.copy()
    A[1, 2:, 2:] = 0.5 * np.eye(2)  # agent 1: damped velocity, neither integrator
    bad = dataclasses.replace(make_scenario("rvo-pair-si"), system=dataclasses.replace(sys, A=A))
    with pytest.raises(ValueError, match="agent 1"):
        make_expert("rvo", bad)


def test_bad_names_and_shapes_raise():
    scenario = make_scenario("rvo-pair-si")
    with pytest.raises(ValueError, match="rvo.*vector_field"):
        make_expert("orca", scenario)
    with pytest.raises(ValueError, match="weight"):
        make_expert("rvo", scenario, weight=-1.0)
    with pytest.raises(ValueError, match="bad option"):
        make_expert("vector_field", scenario, weight=1.0)
    expert = make_expert("rvo", scenario)
    with pytest.raises(ValueError, match=r"obs: expected shape .*got \(4, 2, 7\)"):
        expert(np.zeros((4, 2, 7)))
    with pytest.raises(ValueError, match="obs: expected shape"):
        expert(np.zeros((3, 8)))
    with pytest.raises(ValueError, match="obs: expected shape"):
        expert.agent_policy(0)(np.zeros((5, 2, 8)))
    with pytest.raises(ValueError, match="NaN"):
        expert(np.full((2, 8), np.nan))
    with pytest.raises(ValueError, match="agent"):
        expert.agent_policy(2)
    with pytest.raises(ValueError, match="scenario"):
        make_expert("rvo", "rvo-pair-si")


def test_custom_systems():
    """Experts read the dynamics from the matrices: a DI with dt = 0.25 and a SI pair."""
    for dyn in (double_integrator(0.25), single_integrator()):
        system = MultiAgentSystem.homogeneous(
            2, dyn, u_max=1.0, position_low=0, position_high=10, velocity_max=1.0
        )
        scenario = Scenario(
            name="custom",
            system=system,
            start_positions=np.array([[1.0, 5.0], [9.0, 5.2]]),
            start_jitter=0.0,
            goals=np.array([[9.0, 5.0], [1.0, 5.2]]),
            goal_radius=0.5,
            expert="rvo",
            max_steps=200,
            view=(0, 10, 0, 10),
        )
        traj = rollout(scenario, VectorFieldExpert(scenario), [0], steps=3)
        assert np.all(np.isfinite(traj))
        traj = rollout(scenario, make_expert("rvo", scenario), [0])
        assert not collided(scenario, traj).any()
        assert np.all(goal_distance(scenario, traj)[-1] <= 0.5)


# -- through the environment --
def test_rvo_through_the_parallel_env():
    import rebar_env

    env = rebar_env.parallel_env("rvo-pair-si")
    expert = make_expert("rvo", env.scenario)
    policies = {agent: expert.agent_policy(i) for i, agent in enumerate(env.possible_agents)}
    observations, infos = env.reset(seed=3)
    terminated = False
    collided_any = False
    for _ in range(env.scenario.max_steps):
        actions = {a: policies[a](observations[a]).astype(np.float32) for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        collided_any |= any(info["collided"] for info in infos.values())
        if any(terminations.values()) or any(truncations.values()):
            terminated = all(terminations.values())
            break
    assert terminated, "the episode did not end with both agents at their goals"
    assert all(info["goal_reached"] for info in infos.values())
    assert not collided_any
    env.close()
