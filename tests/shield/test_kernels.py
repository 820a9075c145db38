"""The shield's compiled accept test against the same test in numpy, with the system's own dynamics
step (:meth:`MultiAgentSystem.step`), per-agent dynamics."""

from __future__ import annotations

import numpy as np

from rebar_env import MultiAgentSystem, Polygon
from shield.runtime.kernels import proposal_clear


def _numpy_clear(proposed, y, A, B, c, u_low, u_high, radius, neg_x_low, x_high, pi, pj, dirs,
                 threshold, n_steps, n_facets):  # fmt: skip
    system = MultiAgentSystem(A, B, c, u_low, u_high, -neg_x_low, x_high, np.zeros_like(y),
                              Polygon.box(1.0))  # fmt: skip
    u = system.clip_control(proposed)
    nxt = system.step(y, u, clipped=True)
    in_x = np.all((-nxt + radius <= neg_x_low) & (nxt + radius <= x_high))
    center = nxt[pj, :2] - nxt[pi, :2]
    dots = np.einsum("pd,pdk->pk", center, dirs)
    separated = (dots < threshold).reshape(len(pi), -1, n_facets)[:, :n_steps].any(axis=2)
    return u, nxt, bool(in_x and separated.all())


def test_proposal_clear_matches_numpy_with_per_agent_dynamics():
    rng = np.random.default_rng(5)
    n, k, steps = 4, 6, 2
    pi, pj = np.triu_indices(n, 1)
    pi, pj = pi.astype(np.int64), pj.astype(np.int64)
    outcomes = {True: 0, False: 0}
    for _ in range(400):
        A = rng.normal(size=(n, 4, 4)) * 0.3 + np.eye(4)
        B = rng.normal(size=(n, 4, 2)) * 0.2
        c = rng.normal(size=(n, 4)) * 0.01
        u_low, u_high = -rng.uniform(0.2, 1, (n, 2)), rng.uniform(0.2, 1, (n, 2))
        radius = rng.uniform(0, 0.05, (n, 4))
        x_low, x_high = -rng.uniform(2.5, 4, (n, 4)), rng.uniform(2.5, 4, (n, 4))
        y = rng.uniform(-2, 2, (n, 4))
        proposed = rng.uniform(-1.5, 1.5, (n, 2))
        angles = rng.uniform(0, 2 * np.pi, (len(pi), steps * k))
        dirs = np.ascontiguousarray(np.stack([np.cos(angles), np.sin(angles)], axis=1))
        threshold = rng.uniform(-1.5, 0.5, (len(pi), steps * k))
        threshold[:, k - 1] = -np.inf  # a padding facet never separates
        args = (proposed, y, A, B, c, u_low, u_high, radius, -x_low, x_high, pi, pj, dirs,
                threshold, steps, k)  # fmt: skip
        u, nxt = np.empty_like(proposed), np.empty_like(y)
        clear = proposal_clear(*args, u, nxt)
        u_np, nxt_np, clear_np = _numpy_clear(*args)
        assert np.array_equal(u, u_np)
        np.testing.assert_allclose(nxt, nxt_np, rtol=1e-13, atol=1e-13)
        assert clear == clear_np
        outcomes[clear] += 1
    assert min(outcomes.values()) > 20  # both answers are exercised
