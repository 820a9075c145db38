"""BatchedCore's blocks of per-step arrays and its noise drawn ahead: nothing a caller can see
depends on them.

A step writes a row of a block (a new block when one is full) and, with a generator that can
step back (PCG64), draws the noise of the next rows at once. These tests compare such a core with
one that draws one row per step (the path of generators that cannot step back), across block
boundaries, full and masked resets, a refused (NaN) step and a caller reading and drawing from
``core.rng`` between steps: every array and the generator's state must be the same.
"""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env import BatchedCore, make_scenario, parallel_env


def _pair(name, batch, **overrides):
    """Two cores on the same seed; the second draws one row of noise per step."""
    sc = make_scenario(name, **overrides)
    ahead, per_step = BatchedCore(sc, batch, rng=11), BatchedCore(sc, batch, rng=11)
    per_step._can_rewind = False  # the path of a generator without ``advance``
    return ahead, per_step


def _arrays(core):
    return {
        name: getattr(core, name).copy()
        for name in ("state", "measured", "last_control", "rewards", "goal_reached",
                     "pair_collided", "collided", "out_of_domain", "terminated", "truncated",
                     "steps")  # fmt: skip
    }


def _same(a, b):
    for (name, x), y in zip(a.items(), b.values(), strict=True):
        assert x.tobytes() == y.tobytes(), name


@pytest.mark.parametrize(
    "name, batch, overrides",
    [("rvo-pair-di", 1, {}), ("circle-swap", 3, {"n_agents": 5, "measurement": "independent"}),
     ("circle-swap", 4, {"n_agents": 30, "measurement": "independent"})],  # fmt: skip
)
def test_noise_drawn_ahead_changes_nothing(name, batch, overrides):
    ahead, per_step = _pair(name, batch, **overrides)
    assert ahead._can_rewind and ahead._noise_size > 0
    rng = np.random.default_rng(0)
    steps = 3 * ahead._pool_len + 7  # across block boundaries
    for core in (ahead, per_step):
        core.reset()
    for t in range(steps):
        u = rng.uniform(-1.5, 1.5, size=(batch, ahead.n_agents, 2)) * ahead.system.u_high
        outs = [core.step(u)[0].copy() for core in (ahead, per_step)]
        assert outs[0].tobytes() == outs[1].tobytes()
        _same(_arrays(ahead), _arrays(per_step))
        if t % 5 == 2:  # a step the kernel refuses (the env's path): nothing changes, nor the
            bad = u.copy()  # stream
            bad[-1, 0, 1] = np.nan
            for core in (ahead, per_step):
                with pytest.raises(ValueError, match="NaN"):
                    core._advance_arrays(bad)
        if t % 7 == 3:  # the caller draws from the generator between steps
            draws = [core.rng.random(3) for core in (ahead, per_step)]
            assert draws[0].tobytes() == draws[1].tobytes()
        done = ahead.done
        if done.any():
            for core in (ahead, per_step):
                core.reset(mask=done.copy())
        if t % 11 == 10:
            for core in (ahead, per_step):
                core.reset()
    assert ahead.rng.bit_generator.state == per_step.rng.bit_generator.state


def test_refused_step_at_a_block_boundary_changes_nothing():
    """The dict API's NaN test is the compiled step's: refused where the step would start a new
    block, the env is as before and goes on as a twin that never saw the bad action."""
    env, twin = parallel_env("circle-swap", n_agents=3), parallel_env("circle-swap", n_agents=3)
    env.reset(seed=4), twin.reset(seed=4)
    core = env.core
    good = {a: np.full(2, 0.1) for a in env.possible_agents}
    while core._k != core._pool_len - 1:  # the next step starts a new block
        env.step(good), twin.step(good)
        if not env.agents:
            env.reset(), twin.reset()
    before = _arrays(core)
    with pytest.raises(ValueError, match="agent_2.*NaN or infinite"):
        env.step({**good, "agent_2": np.array([np.inf, 0.0])})
    _same(_arrays(core), before)
    for _ in range(3):
        a, b = env.step(good)[0], twin.step(good)[0]
        for agent in env.possible_agents:
            assert a[agent].tobytes() == b[agent].tobytes()
        _same(_arrays(core), _arrays(twin.core))


def test_arrays_kept_across_blocks_keep_their_values():
    """With one row per block (a large batch) every step's arrays are in a new block."""
    core = BatchedCore(make_scenario("circle-swap", n_agents=30), 8, rng=0)
    assert core._pool_len == 1
    core.reset()
    kept = []
    for t in range(6):
        obs, rew, *_ = core.step(np.full((8, 30, 2), 0.2 * (-1) ** t))
        kept.append((obs, obs.copy(), rew, rew.copy(), core.state, core.state.copy()))
    for arr, copy, *rest in kept:
        assert arr.tobytes() == copy.tobytes()
        for x, y in zip(rest[::2], rest[1::2], strict=True):
            assert x.tobytes() == y.tobytes()


def test_env_np_random_stands_where_one_draw_per_step_leaves_it():
    """Draws from ``env.np_random`` between steps continue the stream of a draw per step."""
    ahead, per_step = parallel_env("rvo-pair-di"), parallel_env("rvo-pair-di")
    u = {a: np.full(2, 0.3) for a in ahead.possible_agents}
    for env in (ahead, per_step):
        env.reset(seed=5)
    per_step.core._can_rewind = False  # after the reset, which sets the generator
    for _ in range(4):
        obs = [env.step(u)[0] for env in (ahead, per_step)]
        assert obs[0]["agent_1"].tobytes() == obs[1]["agent_1"].tobytes()
        draws = [env.np_random.random(2) for env in (ahead, per_step)]
        assert draws[0].tobytes() == draws[1].tobytes()
