"""BatchedCore: exact dynamics, collisions, noise, rewards, episode ends, resets, bad inputs."""

import numpy as np
import pytest

from rebar_env import BatchedCore, Polygon, make_scenario
from rebar_env.core import RewardConfig


def _core(name="rvo-pair-si", batch=1, rng=0, core_kw=None, **overrides):
    return BatchedCore(make_scenario(name, **overrides), batch, rng=rng, **(core_kw or {}))


def test_shapes_and_dtypes():
    core = _core("circle-swap", batch=3, n_agents=5)
    obs = core.reset()
    assert obs.shape == (3, 5, 20) and obs.dtype == np.float32
    out, rew, term, trunc, info = core.step(np.zeros((3, 5, 2)))
    assert out.shape == (3, 5, 20) and out.dtype == np.float32
    assert rew.shape == (3, 5) and term.shape == (3,) and trunc.shape == (3,)
    assert info["state"].shape == (3, 5, 4)
    assert info["pair_collided"].shape == (3, 10)
    for key in ("goal_reached", "collided", "out_of_domain", "cost"):
        assert info[key].shape == (3, 5)
    assert core.shared_obs.shape == (3, 20)


def test_single_integrator_by_hand():
    core = _core(eps=0.0)
    x0 = np.array([[1.0, 5.0, 0.0, 0.0], [5.0, 1.0, 0.0, 0.0]])
    core.reset(initial_state=x0)
    obs, *_ = core.step(np.array([[[0.5, -0.25], [3.0, -3.0]]]))  # agent 1 clipped to +-1
    expected = np.array([[1.5, 4.75, 0.5, -0.25], [6.0, 0.0, 1.0, -1.0]])
    np.testing.assert_array_equal(core.state[0], expected)
    np.testing.assert_array_equal(obs[0, 0], expected.reshape(-1).astype(np.float32))
    np.testing.assert_array_equal(core.last_control[0], [[0.5, -0.25], [1.0, -1.0]])


@pytest.mark.parametrize("dt", [1.0, 0.5])
def test_double_integrator_by_hand(dt):
    core = _core("rvo-pair-di", eps=0.0, dt=dt)
    x0 = np.array([[1.0, 5.0, 0.5, -0.5], [5.0, 1.0, 0.0, 0.0]])
    core.reset(initial_state=x0)
    core.step(np.array([[1.0, 2.0], [-2.0, 0.0]]))
    h = 0.5 * dt * dt
    expected = np.array(
        [
            [1.0 + dt * 0.5 + h * 1.0, 5.0 - dt * 0.5 + h * 2.0, 0.5 + dt, -0.5 + 2 * dt],
            [5.0 - h * 2.0, 1.0, -2.0 * dt, 0.0],
        ]
    )
    np.testing.assert_allclose(core.state[0], expected, rtol=0, atol=1e-14)


def test_matches_system_step_over_random_rollouts():
    core = _core("crossing", batch=4, n_agents=6)
    core.reset()
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = core.state.copy()
        u = rng.uniform(-3, 3, size=(4, 6, 2))
        core.step(u)
        np.testing.assert_array_equal(core.state, core.system.step(x, u))


def test_heterogeneous_dynamics_use_the_system_step():
    import dataclasses

    sc = make_scenario("rvo-pair-si", eps=0.0)
    A = sc.system.A.copy()
    A[1] = np.eye(4)
    sc = dataclasses.replace(sc, system=dataclasses.replace(sc.system, A=A))
    core = BatchedCore(sc, 2, rng=0)
    core.reset()
    x = core.state.copy()
    u = np.full((2, 2, 2), 0.5)
    core.step(u)
    np.testing.assert_array_equal(core.state, sc.system.step(x, u))


def test_collision_boundary_cases():
    # box radius 1: relative positions exactly on the facet collide, 2^-40 beyond does not
    core = _core("circle-swap", n_agents=3, eps=0.0, collision=1.0)
    cases = [
        ([0.0, 0.0], [1.0, 0.0], True),
        ([0.0, 0.0], [1.0, 1.0], True),  # corner
        ([0.0, 0.0], [1.0 + 2.0**-40, 0.0], False),
        ([2.0, 3.0], [2.0, 2.0], True),
        ([2.0, 3.0], [2.0, 2.0 - 2.0**-40], False),
        ([0.0, 0.0], [0.0, 0.0], True),
    ]
    for p0, p1, want in cases:
        x0 = np.zeros((3, 4))
        x0[0, :2], x0[1, :2], x0[2, :2] = p0, p1, [-5.0, -5.0]
        core.reset(initial_state=x0)
        assert core.pair_collided[0].tolist() == [want, False, False], (p0, p1)
        assert core.collided[0].tolist() == [want, want, False]
        assert core.system.in_collision(x0).tolist() == [want, False, False]


def test_collision_flags_equal_system_in_collision():
    # integer grid positions: many relative positions lie exactly on the boundary
    for coll in (1.0, Polygon.from_vertices([[1, 0], [0, 1], [-1, 0], [0, -1]])):
        core = _core("circle-swap", batch=64, n_agents=8, collision=coll)
        rng = np.random.default_rng(3)
        x = np.zeros((64, 8, 4))
        x[..., :2] = rng.integers(-2, 3, size=(64, 8, 2)).astype(float)
        flags = core.in_collision(x)
        np.testing.assert_array_equal(flags, core.system.in_collision(x))
        assert 0 < flags.mean() < 1
        core.reset(initial_state=x)
        i, j = core.system.pair_index
        per_agent = np.zeros((64, 8), dtype=bool)
        for p in range(len(i)):
            per_agent[:, i[p]] |= flags[:, p]
            per_agent[:, j[p]] |= flags[:, p]
        np.testing.assert_array_equal(core.collided, per_agent)


def test_general_collision_polygon_matches_system_in_collision():
    tri = Polygon.from_vertices([[-0.7, -0.4], [0.9, -0.2], [0.1, 0.8]])
    core = _core("circle-swap", batch=128, n_agents=10, collision=tri)
    x = np.random.default_rng(4).uniform(-2.0, 2.0, size=(128, 10, 4))
    flags = core.in_collision(x)
    np.testing.assert_array_equal(flags, core.system.in_collision(x))
    assert 0 < flags.mean() < 1


def test_noise_is_bounded_by_eps_and_clipped_to_the_domain():
    eps = np.array([0.5, 0.5, 0.2, 0.2])
    core = _core("rvo-pair-si", batch=256, eps=eps)
    x0 = np.array([[0.0, 5.0, 0.0, 0.0], [5.0, 10.0, 0.0, 0.0]])  # on the domain edge
    core.reset(initial_state=x0)
    sys_ = core.system
    dev = []
    for _ in range(5):
        obs = core.observations.reshape(256, 2, 2, 4).astype(np.float64)
        x = core.state[:, None]
        ref = np.clip(x, sys_.x_low, sys_.x_high)
        assert np.all(np.abs(obs - ref) <= eps + 1e-6)
        assert np.all(obs >= sys_.x_low.astype(np.float32)) and np.all(
            obs <= sys_.x_high.astype(np.float32)
        )
        dev.append(np.abs(obs - ref).max(axis=(0, 1, 2)))
        core.step(np.zeros((256, 2, 2)))
    # noise is really there, nearly up to eps in every component
    assert np.all(np.max(dev, axis=0) > 0.9 * eps)
    # the edge is clipped: x of agent 0 never below 0, y of agent 1 never above 10, and hits it
    obs = core.observations.reshape(256, 2, 2, 4)
    assert obs[:, :, 0, 0].min() == 0.0 and obs[:, :, 1, 1].max() == 10.0


def test_shared_versus_independent_measurement():
    shared = _core("circle-swap", batch=2, n_agents=4)
    obs = shared.reset()
    assert shared.measured.shape == (2, 1, 4, 4)
    np.testing.assert_array_equal(obs[:, 0], obs[:, 3])
    indep = _core("circle-swap", batch=2, n_agents=4, measurement="independent")
    obs = indep.reset()
    assert indep.system.measurement == "independent"
    assert indep.measured.shape == (2, 4, 4, 4)
    assert not np.array_equal(obs[:, 0], obs[:, 1])
    truth = indep.state.reshape(2, 1, 16)
    assert np.all(np.abs(obs - truth) <= np.tile(indep.system.eps.reshape(-1), 1) + 1e-6)
    with pytest.raises(ValueError, match="measurement"):
        _ = indep.shared_obs


def test_reward_is_progress_minus_penalties():
    cfg = RewardConfig(collision_penalty=5.0, control_cost=0.01)
    core = _core(eps=0.0, core_kw={"rewards": cfg})
    # agent 0 at (1,5) -> goal (9,5); agent 1 at (5,1) -> goal (5,9)
    core.reset(initial_state=np.array([[1.0, 5.0, 0, 0], [5.0, 1.0, 0, 0]]))
    _, rew, *_ = core.step(np.array([[1.0, 0.0], [0.0, -1.0]]))
    np.testing.assert_allclose(rew[0], [1.0 - 0.01, -1.0 - 0.01])
    # now in collision: both pay the penalty
    core.reset(initial_state=np.array([[4.0, 4.0, 0, 0], [4.5, 4.0, 0, 0]]))
    _, rew, _, _, info = core.step(np.zeros((2, 2)))
    assert info["collided"][0].all() and info["cost"][0].tolist() == [1.0, 1.0]
    np.testing.assert_allclose(rew[0], [-5.0, -5.0])
    with pytest.raises(ValueError, match="control_cost"):
        RewardConfig(control_cost=-1.0)


def test_termination_truncation_and_collision_option():
    core = _core(eps=0.0, max_steps=3)
    goals = core.scenario.goals
    start = np.concatenate([goals - [[1.0, 0.0], [0.0, 1.0]], np.zeros((2, 2))], axis=1)
    core.reset(initial_state=start)
    _, _, term, trunc, info = core.step(np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert term.tolist() == [True] and trunc.tolist() == [False]
    assert info["goal_reached"][0].all()
    core.reset(initial_state=start)
    for k in range(3):
        _, _, term, trunc, _ = core.step(np.zeros((2, 2)))
        assert not term[0] and trunc[0] == (k == 2)
    near = np.array([[4.0, 4.0, 0, 0], [4.5, 4.0, 0, 0]])
    plain = _core(eps=0.0)
    plain.reset(initial_state=near)
    assert not plain.step(np.zeros((2, 2)))[2][0]
    strict = _core(eps=0.0, core_kw={"terminate_on_collision": True})
    strict.reset(initial_state=near)
    assert strict.step(np.zeros((2, 2)))[2][0]


def test_out_of_domain_flag():
    core = _core("rvo-pair-di", eps=0.0)
    core.reset(initial_state=np.array([[9.5, 5.0, 1.0, 0.0], [5.0, 5.0, 0.0, 0.0]]))
    core.step(np.array([[2.0, 0.0], [0.0, 0.0]]))  # x -> 9.5 + 1 + 1 = 11.5, vx -> 3
    assert core.out_of_domain[0].tolist() == [True, False]
    # the observation stays inside X even though the true state left it
    assert core.observations[0, 0, 0] <= 10.0


def test_masked_reset_only_touches_masked_envs():
    core = _core("circle-swap", batch=4, n_agents=3)
    core.reset()
    for _ in range(3):
        core.step(np.ones((4, 3, 2)))
    before = core.state.copy()
    kept = core.measured.copy()
    core.reset(mask=np.array([True, False, True, False]))
    np.testing.assert_array_equal(core.state[[1, 3]], before[[1, 3]])
    np.testing.assert_array_equal(core.measured[[1, 3]], kept[[1, 3]])
    assert not np.array_equal(core.state[[0, 2]], before[[0, 2]])
    assert core.steps.tolist() == [0, 3, 0, 3]


def test_seeding_reproduces_everything():
    a, b = _core("circle-swap", batch=2, n_agents=4), _core("circle-swap", batch=2, n_agents=4)
    oa, ob = a.reset(rng=7), b.reset(rng=7)
    np.testing.assert_array_equal(oa, ob)
    u = np.random.default_rng(0).uniform(-1, 1, (2, 4, 2))
    np.testing.assert_array_equal(a.step(u)[0], b.step(u)[0])
    assert not np.array_equal(a.reset(rng=8), b.reset(rng=9))


def test_arrays_handed_out_stay_valid():
    core = _core()
    obs0 = core.reset()
    state0 = core.state
    s0 = state0.copy()
    core.step(np.ones((1, 2, 2)))
    np.testing.assert_array_equal(state0, s0)
    assert not np.array_equal(core.observations, obs0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda c: c.step(np.zeros((1, 3, 2))), "actions: expected shape"),
        (lambda c: c.step(np.array([[[0.0, np.nan], [0.0, 0.0]]])), "agent_0"),
        (lambda c: c.step(np.array([[[0.0, 0.0], [np.inf, 0.0]]])), "agent_1"),
        (lambda c: c.reset(mask=np.array([1])), "mask"),
        (lambda c: c.reset(initial_state=np.zeros((3, 4))), "initial_state"),
        (lambda c: c.reset(initial_state=np.full((2, 4), np.nan)), "initial_state"),
        (lambda c: c.reset(rng="seed"), "rng"),
    ],
)
def test_bad_inputs(make, match):
    core = _core()
    core.reset()
    with pytest.raises(ValueError, match=match):
        make(core)


def test_bad_construction():
    sc = make_scenario("rvo-pair-si")
    with pytest.raises(ValueError, match="batch_size"):
        BatchedCore(sc, 0)
    with pytest.raises(ValueError, match="max_steps"):
        BatchedCore(sc, max_steps=0)
    with pytest.raises(ValueError, match="scenario"):
        BatchedCore("rvo-pair-si")
    with pytest.raises(RuntimeError, match="reset"):
        BatchedCore(sc).step(np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="first reset"):
        BatchedCore(sc, 2).reset(mask=np.array([True, False]))
