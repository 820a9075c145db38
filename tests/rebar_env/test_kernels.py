"""The compiled step (:mod:`rebar_env.kernels`) gives the numpy step's numbers, bit for bit.

The reference below is the numpy code the kernels replaced, operation by operation (the
measurement, the flags, the rewards, the episode ends). Each test steps a real core and the
reference from the same state, controls and generator state and compares the bytes, on random
rollouts and on states placed exactly on the boundaries (collision facets, the domain, the goal
radius, signed zeros).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from rebar_env import BatchedCore, Polygon, make_scenario
from rebar_env import kernels as K


def reference_step(core: BatchedCore, x_prev, dist_prev, steps_prev, u, rng):
    """The numpy step before the kernels: returns every per-step array of the core."""
    sys_ = core.system
    u = np.maximum(np.minimum(u, sys_.u_high), sys_.u_low)
    x = sys_.step(x_prev, u, clipped=True)
    shape = (x.shape[0], core.n_measurements, core.n_agents, 4)
    if np.any(sys_.eps > 0):
        noise = rng.uniform(-1.0, 1.0, size=shape)
        noise *= sys_.eps
        noise += x[:, None]
    else:
        noise = np.broadcast_to(x[:, None], shape).copy()
    np.minimum(noise, sys_.x_high, out=noise)
    np.maximum(noise, sys_.x_low, out=noise)
    d = x[..., :2] - core.goals
    dist = np.hypot(d[..., 0], d[..., 1])
    goal = dist <= core.scenario.goal_radius
    pc = core.in_collision(x)  # the numpy facet-by-facet test, still the core's public method
    col = np.zeros((x.shape[0], core.n_agents), dtype=bool)
    for p, (i, j) in enumerate(sys_.pairs):
        col[:, i] |= pc[:, p]
        col[:, j] |= pc[:, p]
    ood = ~((x >= sys_.x_low) & (x <= sys_.x_high)).all(axis=-1)
    rc = core.reward_config
    rew = dist_prev - dist
    if rc.progress_weight != 1.0:
        rew *= rc.progress_weight
    if rc.collision_penalty:
        rew -= rc.collision_penalty * col
    if rc.control_cost:
        rew -= rc.control_cost * np.einsum("bni,bni->bn", u, u)
    steps = steps_prev + 1
    term = goal.all(axis=1)
    if core.terminate_on_collision:
        term |= pc.any(axis=1)
    trunc = (steps >= core.max_steps) & ~term
    obs = noise.reshape(x.shape[0], core.n_measurements, -1)
    obs = np.broadcast_to(obs, (x.shape[0], core.n_agents, obs.shape[-1])).astype(np.float32)
    return dict(state=x, last_control=u, measured=noise, observations=obs, _dist=dist,
                goal_reached=goal, pair_collided=pc, collided=col, out_of_domain=ood,
                rewards=rew, steps=steps, terminated=term, truncated=trunc)  # fmt: skip


def assert_same_bits(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (what, a.dtype, b.dtype, a.shape, b.shape)
    assert a.tobytes() == b.tobytes(), what


def step_both(core: BatchedCore, u):
    x_prev, dist_prev, steps_prev = core.state, core._dist, core.steps
    rng = copy.deepcopy(core.rng)
    want = reference_step(core, x_prev, dist_prev, steps_prev, u, rng)
    obs, *_ = core.step(u)
    got = {k: getattr(core, k) for k in want if k != "observations"}
    got["observations"] = obs
    for key in want:
        assert_same_bits(got[key], want[key], key)
    assert rng.random() == core.rng.random()  # the generator advanced by the same draws


CASES = [
    ("rvo-pair-si", {}, 1, {}),
    ("rvo-pair-di", {"dt": 0.3}, 5, {"terminate_on_collision": True}),
    ("circle-swap", {"n_agents": 7, "measurement": "independent"}, 3, {}),
    ("crossing", {}, 2, {"rewards": {"progress_weight": 0.7, "collision_penalty": 0.0}}),
    ("vector-field-10", {}, 2, {"rewards": {"control_cost": 0.0}}),
    ("rvo-pair-si", {"eps": 0.0}, 4, {}),
    ("circle-swap", {"n_agents": 4, "collision": Polygon.from_vertices(
        [(1.3, 0.0), (0.2, 0.9), (-0.8, 0.4), (-0.6, -0.7), (0.5, -0.8)])}, 3, {}),
]  # fmt: skip


@pytest.mark.parametrize("name, overrides, batch, core_kw", CASES)
def test_random_rollouts_equal_the_numpy_step(name, overrides, batch, core_kw):
    core = BatchedCore(make_scenario(name, **overrides), batch, rng=3, **core_kw)
    core.reset()
    rng = np.random.default_rng(0)
    high = core.system.u_high
    for t in range(300):
        step_both(core, rng.uniform(-1.6, 1.6, size=(batch, core.n_agents, 2)) * high)
        if core.done.any():
            core.reset(mask=core.done)
        if t % 50 == 49:  # jump anywhere, far outside X too
            core.reset(initial_state=rng.uniform(-30, 30, size=(batch, core.n_agents, 4)))


def test_boundaries_and_signed_zeros_equal_the_numpy_step():
    """States on the collision facets, the domain's faces and the goal radius, and -0.0 in the
    state and the controls: the kernel's ties are numpy's."""
    sc = make_scenario("circle-swap", n_agents=3, eps=0.0)
    core = BatchedCore(sc, 6, rng=0)
    core.reset()
    lo, hi = sc.system.x_low, sc.system.x_high
    x = np.zeros((6, 3, 4))
    x[0] = [[1.0, 1.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0], [3.0, 2.0, -0.0, -0.0]]  # rel = +-d
    x[1] = [lo[0], hi[1], lo[2]]  # every coordinate on the domain's faces
    x[2, :, :2] = sc.goals + [sc.goal_radius, 0.0]  # on the goal radius
    x[3] = -0.0
    x[4] = [[-0.0, 0.0, -0.0, 0.0], [1.0, -0.0, 0.0, -0.0], [0.0, 1.0, -0.0, -0.0]]
    x[5] = hi + 1.0
    core.reset(initial_state=x)
    u = np.zeros((6, 3, 2))
    u[3:] = -0.0
    u[1] = sc.system.u_high[None]
    for _ in range(3):
        core.reset(initial_state=x)
        step_both(core, u)
        u = -u


def test_all_finite():
    u = np.array([[[-0.0, -0.0], [0.0, 5.0]], [[3.0, -3.0], [-0.0, 0.0]]])
    assert K.all_finite(u)
    for bad in (np.nan, np.inf, -np.inf):
        v = u.copy()
        v[1, 0, 1] = bad
        assert not K.all_finite(v)


def test_facet_kinds():
    facets = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.6, 0.8], [2.0, 0.0]])
    want = [K.FACET_X_LE, K.FACET_X_GE, K.FACET_Y_LE, K.FACET_Y_GE, K.FACET_GENERAL, 0]
    assert K.facet_kinds(facets).tolist() == want and K.FACET_GENERAL == 0


def test_arrays_handed_out_stay_valid():
    """Every step's arrays are new (slices of a fresh block): what a caller kept from an
    earlier step keeps that step's values."""
    core = BatchedCore(make_scenario("rvo-pair-si"), 1, rng=0)
    core.reset()
    kept = []
    assert core._pool_len < 1000
    for t in range(3 * core._pool_len):  # three blocks of steps
        obs, rew, term, trunc, info = core.step(np.full((1, 2, 2), 0.3 * (-1) ** t))
        kept.append((obs.copy(), obs, rew.copy(), rew, info["state"].copy(), info["state"]))
        if core.done.any():
            core.reset()
    for obs_copy, obs, rew_copy, rew, state_copy, state in kept:
        assert_same_bits(obs, obs_copy, "observations")
        assert_same_bits(rew, rew_copy, "rewards")
        assert_same_bits(state, state_copy, "state")
