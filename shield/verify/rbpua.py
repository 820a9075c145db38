"""Relative backprojection set *under*-approximations (RBPUAs) by dense sampling.

Sample true joint states in X (uniformly, plus a share concentrated where the pair can reach the
target next step), measure them with the system's noise (``clip(s + e, X)``, ``e`` uniform in the
eps box; one draw shared by both policies or one per policy), step with the real policies (clipped
to U) and the exact dynamics, and keep the current relative positions of the samples whose next
relative position lies in the target. Every kept point is a true member of the backprojection set,
so their convex hull is inside the tightest convex over-approximation; ``area(RBPOA) /
area(hull)`` measures how tight an RBPOA is (and a kept point outside the RBPOA would disprove it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork

__all__ = ["area_ratio", "one_step_reach", "rbpua_samples", "sample_states", "simulate_step"]


def one_step_reach(system: MultiAgentSystem, agent: int) -> NDArray[np.float64]:
    """Bound on ``|p' - p|`` per axis for ``agent`` over X and U (interval arithmetic)."""
    A = system.A[agent] - np.eye(system.state_dim)
    M = np.hstack([A, system.B[agent]])[:2]
    lo = np.concatenate([system.x_low[agent], system.u_low[agent]])
    hi = np.concatenate([system.x_high[agent], system.u_high[agent]])
    c = system.c[agent][:2]
    top = np.maximum(M, 0) @ hi + np.minimum(M, 0) @ lo + c
    bot = np.maximum(M, 0) @ lo + np.minimum(M, 0) @ hi + c
    return np.maximum(np.abs(top), np.abs(bot))


def sample_states(
    system: MultiAgentSystem,
    i: int,
    j: int,
    n: int,
    rng: np.random.Generator,
    *,
    near_fraction: float = 0.7,
    target: Polygon | None = None,
    horizon: int = 1,
) -> NDArray[np.float64]:
    """``n`` joint states in X, a share ``near_fraction`` with ``p_j - p_i`` near the target.

    :param system: the system.
    :param i: first agent of the pair.
    :param j: second agent.
    :param n: number of states.
    :param rng: random generator.
    :param near_fraction: share of states whose relative position is drawn uniformly in the
        target's bounding box grown by the agents' ``horizon``-step reach (then clipped to X).
    :param target: the target polygon (default: the collision set).
    :param horizon: how many steps of reach to grow the box by.
    """
    lo, hi = system.x_low, system.x_high
    s = rng.uniform(lo, hi, size=(n, system.n_agents, system.state_dim))
    m = int(round(near_fraction * n))
    if m:
        target = target if target is not None else system.collision
        v = target.vertices
        grow = horizon * (one_step_reach(system, i) + one_step_reach(system, j))
        box_lo, box_hi = v.min(axis=0) - grow, v.max(axis=0) + grow
        delta = rng.uniform(box_lo, box_hi, size=(m, 2))
        s[:m, j, :2] = np.clip(s[:m, i, :2] + delta, lo[j, :2], hi[j, :2])
    return s


def simulate_step(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    s: NDArray[np.float64],
    rng: np.random.Generator,
    agents: Sequence[int],
    *,
    noise_low: float = -1.0,
) -> NDArray[np.float64]:
    """Next states of ``agents`` (shape ``(n, len(agents), 4)``) from true joint states ``s``.

    :param system: the system.
    :param networks: one policy per agent.
    :param s: ``(n, N, 4)`` true joint states.
    :param rng: random generator for the measurement noise.
    :param agents: which agents to step.
    :param noise_low: the noise is ``eps * U(noise_low, 1)``; ``-1`` is the real (symmetric) model.
    """
    n = s.shape[0]

    def measure() -> NDArray[np.float64]:
        e = rng.uniform(noise_low, 1.0, size=s.shape) * system.eps
        return system.clip_state(s + e).reshape(n, -1)

    y_shared = measure() if system.measurement == "shared" else None
    ys = [y_shared if y_shared is not None else measure() for _ in agents]
    return closed_loop_step(system, networks, s, ys, agents)


def closed_loop_step(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    s: NDArray[np.float64],
    measurements: Sequence[NDArray[np.float64]],
    agents: Sequence[int],
) -> NDArray[np.float64]:
    """Next states of ``agents`` (``(n, len(agents), nx)``) from true joint states ``s`` (``(n, N,
    nx)``), the policy of ``agents[k]`` seeing ``measurements[k]`` (``(n, N * nx)``), by the
    system's own dynamics step (:meth:`MultiAgentSystem.step`; the other agents' rows are not
    used)."""
    agents = list(agents)
    u = np.zeros(s.shape[:-1] + (system.control_dim,))
    for k, a in enumerate(agents):
        u[:, a] = networks[a](measurements[k])
    return system.step(s, u)[:, agents]


def reaches_target(
    system: MultiAgentSystem,
    nxt: NDArray[np.float64],
    target: Polygon,
    agents: tuple[int, int],
    next_state_in_domain: bool,
) -> NDArray[np.bool_]:
    """Whether next states ``nxt`` (``(n, 2, 4)``, of ``agents = (i, j)``) put ``p_j - p_i`` in
    ``target`` (and, with ``next_state_in_domain``, both next states in X)."""
    hit = target.contains(nxt[:, 1, :2] - nxt[:, 0, :2])
    if next_state_in_domain:
        hit &= np.all((nxt >= system.x_low[list(agents)]) & (nxt <= system.x_high[list(agents)]),
                      axis=(1, 2))  # fmt: skip
    return hit


def rbpua_samples(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    n: int,
    rng: np.random.Generator,
    *,
    target: Polygon | None = None,
    next_state_in_domain: bool = False,
    batch: int = 200_000,
    near_fraction: float = 0.7,
) -> NDArray[np.float64]:
    """Current relative positions ``p_j - p_i`` of sampled states that reach the target next step.

    :param system: the system.
    :param networks: one policy per agent.
    :param i: first agent.
    :param j: second agent.
    :param n: number of sampled states (each with its own noise draw).
    :param rng: random generator.
    :param target: target polygon in next relative position (default: the collision set).
    :param next_state_in_domain: keep only samples whose next states of ``i, j`` lie in X (match
        the verifier's option of the same name).
    :param batch: samples per vectorised batch.
    :param near_fraction: see :func:`sample_states`.
    :return: ``(m, 2)`` relative positions.
    """
    target = target if target is not None else system.collision
    kept = []
    done = 0
    while done < n:
        b = min(batch, n - done)
        s = sample_states(system, i, j, b, rng, near_fraction=near_fraction, target=target)
        nxt = simulate_step(system, networks, s, rng, (i, j))
        hit = reaches_target(system, nxt, target, (i, j), next_state_in_domain)
        kept.append(s[hit, j, :2] - s[hit, i, :2])
        done += b
    return np.concatenate(kept) if kept else np.zeros((0, 2))


def area_ratio(rbpoa: Polygon, samples: NDArray[np.float64]) -> float:
    """``area(rbpoa) / area(convex hull of samples)`` (``inf`` if the hull is degenerate)."""
    try:
        hull = Polygon.from_vertices(samples)
    except ValueError:
        return float("inf")
    return rbpoa.area / hull.area
