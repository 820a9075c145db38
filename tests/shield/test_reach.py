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
