"""The backup's own reach from a box of true states (:mod:`shield.runtime.reach`): the bounds it
rests on hold, a pair it calls clear never collides, and a pair that can collide is never clear."""

from __future__ import annotations

import numpy as np
import pytest

import rebar_env
from shield.network import ReLUNetwork
from shield.runtime.reach import BackupReach, _with_output_clip, layer_bounds


def _forward(layers, y):
    h = y
    for k, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if k < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


def _random_net(rng, dims, scale: float = 1.0) -> ReLUNetwork:
    ws = [rng.normal(0.0, scale, (o, i)) for i, o in zip(dims[:-1], dims[1:], strict=True)]
    bs = [rng.normal(0.0, 0.5, o) for o in dims[1:]]
    return ReLUNetwork(tuple(ws), tuple(bs))


def test_layer_bounds_hold_on_sampled_inputs():
    """Every pre-activation of a random network (the output clip included), at random inputs of
    random boxes, lies in the bounds :func:`layer_bounds` gives for the box."""
    rng = np.random.default_rng(0)
    for trial in range(30):
        net = _random_net(rng, [6, 8, 8, 2])
        layers = _with_output_clip(net, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
        c = rng.uniform(-3.0, 3.0, 6)
        r = rng.uniform(0.0, 1.5, 6)
        bounds = layer_bounds(layers, c - r, c + r)
        y = c + r * rng.uniform(-1.0, 1.0, (2000, 6))
        y[:64] = c + r * np.sign(rng.uniform(-1.0, 1.0, (64, 6)))  # corners
        h = y
        for k, (w, b) in enumerate(layers[:-1]):
            z = h @ w.T + b
            lo, hi = bounds[k]
            assert np.all(z >= lo) and np.all(z <= hi), (trial, k)
            h = np.maximum(z, 0.0)
        u = _forward(layers, y)
        assert np.allclose(u[:50], np.clip(np.stack([net(v) for v in y[:50]]), -1.0, 1.0))


def _pushing_backup(gain: float) -> list[ReLUNetwork]:
    """Agent 0 stands still; agent 1 moves along x by ``-gain * (y_1x - y_0x)`` (clipped to U):
    it closes in on agent 0 in proportion to the *measured* gap, so the noise matters."""
    dim = 8
    still = ReLUNetwork((np.zeros((2, dim)), np.zeros((2, 2))), (np.zeros(2), np.zeros(2)))
    w0 = np.zeros((2, dim))
    w0[0, 4], w0[0, 0] = 1.0, -1.0  # relu(y_1x - y_0x); the gap stays positive in the tests
    w1 = np.array([[-gain, 0.0], [0.0, 0.0]])
    return [still, ReLUNetwork((w0, w1), (np.zeros(2), np.zeros(2)))]


def _box(gap_lo, gap_hi, y=5.0):
    """True states: agent 0 at (2, y), agent 1 at x in 2 + [gap_lo, gap_hi], same y; at rest."""
    lo = np.array([[2.0, y, 0.0, 0.0], [2.0 + gap_lo, y, 0.0, 0.0]])
    hi = np.array([[2.0, y, 0.0, 0.0], [2.0 + gap_hi, y, 0.0, 0.0]])
    return lo, hi


@pytest.mark.parametrize("measurement", ["shared", "independent"])
def test_clear_exactly_where_no_state_and_noise_can_collide(measurement):
    """``rvo-pair-si`` with noise 0.1 and a collision box of half-width 1: for gaps ``g`` in
    ``[g_lo, 2.6]`` the next gap is ``g - 0.4 (g + e_1 - e_0)`` with ``|e| <= 0.1`` (the control
    stays in U there, or is clipped to -1 where ``g > 2.3``), at least ``0.6 g_lo - 0.08``: the pair
    is clear exactly when ``g_lo > 1.8``. A check that ignored the noise would call
    ``g_lo = 1.75`` clear (``0.6 * 1.75 = 1.05``)."""
    system = rebar_env.make_scenario(
        "rvo-pair-si", eps=[0.1, 0.1, 0.0, 0.0], collision=1.0, measurement=measurement
    ).system
    reach = BackupReach(system, _pushing_backup(0.4), samples=0)  # the MILP alone
    assert reach.clear(*_box(1.85, 2.6))[0]
    assert not reach.clear(*_box(1.75, 2.6))[0]
    assert not reach.clear(*_box(1.5, 1.6))[0]
    # a box that leaves X proves nothing
    lo, hi = _box(1.85, 2.6)
    hi[1, 0] = system.x_high[1, 0] + 1.0
    assert not reach.clear(lo, hi)[0]


def test_a_clear_pair_never_collides_from_its_box():
    """Random boxes around close encounters, random networks as the backup: whenever the check
    calls a pair clear, sampled true states of the box with sampled noise never collide at the
    next step under the backup (clipped to U, exact dynamics); and both answers occur."""
    scenario = rebar_env.make_scenario("rvo-pair-si")
    system = scenario.system
    rng = np.random.default_rng(3)
    seen = {True: 0, False: 0}
    for trial in range(40):
        # small gains: the policies move the agents by about one unit
        nets = [_random_net(rng, [8, 6, 2], scale=0.3) for _ in range(2)]
        reach = BackupReach(system, nets, samples=0)  # the MILP alone
        c = np.zeros((2, 4))
        c[0, :2] = rng.uniform(3.0, 7.0, 2)
        c[1, :2] = c[0, :2] + rng.uniform(-3.5, 3.5, 2)
        c[:, 2:] = rng.uniform(-0.5, 0.5, (2, 2))
        r = np.array([0.3, 0.3, 0.0, 0.0])
        ok = bool(reach.clear(c - r, c + r)[0])
        seen[ok] += 1
        if not ok:
            continue
        s = c + r * rng.uniform(-1.0, 1.0, (4000, 2, 4))
        y = np.clip(s + system.eps * rng.uniform(-1.0, 1.0, s.shape), system.x_low,
                    system.x_high).reshape(4000, -1)  # fmt: skip
        u = np.stack([np.stack([net(v) for net in nets]) for v in y])
        nxt = system.step(s, u)  # clips u to U
        assert not system.in_collision(nxt).any(), trial
    assert min(seen.values()) >= 3, seen


def _right_half_backup() -> list[ReLUNetwork]:
    """Agent 0 stands still; agent 1 moves left by ``min(1, y_1x - 5)`` when it is measured right
    of ``x = 5``, and stands still left of it. Over all of X its RBPOA holds every gap up to 2 in x
    (from the right half); from a box left of ``x = 4``, the backup stands still."""
    dim = 8
    still = ReLUNetwork((np.zeros((2, dim)), np.zeros((2, 2))), (np.zeros(2), np.zeros(2)))
    w0 = np.zeros((1, dim))
    w0[0, 4] = 1.0
    return [still, ReLUNetwork((w0, np.array([[-1.0], [0.0]])), (np.array([-5.0]), np.zeros(2)))]


@pytest.fixture(scope="module")
def right_half(tmp_path_factory):
    from rebar_env.geometry import unit_directions
    from shield.certificate import build_certificate, write_certificate
    from shield.network import save_network
    from shield.verify.rebar import verify_pair

    folder = tmp_path_factory.mktemp("right-half")
    system = rebar_env.make_scenario("rvo-pair-si").system
    nets = _right_half_backup()
    paths = [save_network(n, folder / f"agent_{a}.npz") for a, n in enumerate(nets)]
    D = unit_directions(16)
    res = verify_pair(system, nets, 0, 1, D, steps=1)
    return write_certificate(folder / "cert.json", build_certificate(system, nets, paths, D, [res]))


def test_the_shield_accepts_what_the_backups_reach_proves_and_it_holds(right_half):
    """Agent 0 at (1, 5), agent 1 at (4.2, 5), the learner moving agent 1 left by 1. On the
    seeds whose measurement is certified and whose predicted gap box misses the collision set
    but meets the RBPOA, the RBPOA test alone hands agent 1 to the backup; the backup's reach
    from the predicted box (agent 1 measured left of 5: it stands still) is clear, so the shield
    with ``exact_reach`` applies the proposal as a guarded step. Then the backup, run from the
    true next state, does not collide (the guarantee of the guarded step: the next state is
    certified for the backup)."""
    from shield.runtime.wrapper import ShieldWrapper

    start = np.array([[1.0, 5.0, 0.0, 0.0], [4.2, 5.0, 0.0, 0.0]])
    left = {"agent_0": np.zeros(2), "agent_1": np.array([-1.0, 0.0])}
    tried = 0
    for seed in range(40):
        plain = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), right_half, mode="shield",
                              exact_reach=False)  # fmt: skip
        plain.reset(seed=seed, options={"initial_state": start})
        y = plain.unwrapped.measurement[0]
        centers = plain._pair_centers(plain._next_state(y, np.array([[0.0, 0.0], [-1.0, 0.0]])))
        if not plain.certified_pairs.all() or plain._collision_hits(centers).any():
            continue
        if not plain._predict_hits(centers).any():
            continue  # the RBPOA test accepts it anyway
        tried += 1
        _, _, _, _, infos = plain.step(left)
        assert infos["agent_1"]["shield"]["shield_intervened"]

        env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), right_half, mode="shield",
                            exact_reach=True)  # fmt: skip
        env.reset(seed=seed, options={"initial_state": start})
        _, _, _, _, infos = env.step(left)
        sh = infos["agent_1"]["shield"]
        assert sh["event"] is None and not sh["shield_intervened"], sh
        # the backup from the true next state: no collision at the step after
        backup = env._backup_actions()
        env.step({"agent_0": backup[0], "agent_1": backup[1]})
        assert not env.unwrapped.pair_collisions.any()
    assert tried >= 3, tried
