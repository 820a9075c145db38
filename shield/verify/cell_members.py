"""True members of a pair's backprojection set, for the cell search (:mod:`shield.verify.cells`).

A member is a true joint state of X measured with errors within ``eps`` that the real policies
step into the target; the best member per direction bounds the exact minimum from above and lets
the search drop cell pairs that cannot beat it. Members are only ever offered and checked here,
never assumed: every candidate (sampled, from a local search, or from an LP over the pair's linear
pieces, :class:`shield.verify.pieces.PieceSearch`) is stepped by the real policies first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.verify.cell_boxes import AgentCells
from shield.verify.milp import PairModel
from shield.verify.pair_bounds import interval_pair_bounds
from shield.verify.pieces import PieceSearch
from shield.verify.rbpua import closed_loop_step
from shield.verify.uncertainty import full_region

__all__ = ["Members", "member_pieces", "sample_nodes", "step_violation"]


def step_violation(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    s: NDArray[np.float64],
    e: NDArray[np.float64],
    target: Polygon,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Step true states ``s`` measured with errors ``e`` (``(n, N, nx)`` each, ``|e| <= eps``) by
    the real policies and dynamics; return ``Δ = p_j - p_i`` and how far the next relative
    position is outside ``target`` (``0``: the state is a member of the set)."""
    y = system.clip_state(s + e).reshape(len(s), -1)
    nxt = closed_loop_step(system, networks, s, [y, y], (i, j))
    rel_next = nxt[:, 1, :2] - nxt[:, 0, :2]
    viol = np.maximum(0.0, np.max(rel_next @ target.H.T - target.d, axis=1))
    return s[:, j, :2] - s[:, i, :2], viol


class Members:
    """The best true member of the set found so far per direction (state and error).

    Members come from states sampled in the deciding cell pairs and from a local search around
    them (random steps on the positions and errors of ``i`` and ``j``, kept when they lower
    ``c_k . Δ`` plus a penalty on leaving the target); only states the real policies take into
    the target count. They bound each exact minimum from above and let the search drop the nodes
    that cannot beat them.
    """

    def __init__(self, system, networks, i, j, D, target: Polygon) -> None:
        self.system, self.networks, self.i, self.j, self.D, self.target = (
            system, networks, i, j, D, target)  # fmt: skip
        self.value = np.full(len(D), np.inf)
        self.s: list[NDArray | None] = [None] * len(D)
        self.e: list[NDArray | None] = [None] * len(D)

    def offer(self, s: NDArray, e: NDArray) -> None:
        """Keep the states of ``(s, e)`` that are members and beat the best of some direction: true
        states of X, errors within ``eps``, stepped by the real policies into the target."""
        if not len(s):
            return
        sys_ = self.system
        valid = (np.all((s >= sys_.x_low) & (s <= sys_.x_high), axis=(1, 2))
                 & np.all(np.abs(e) <= sys_.eps, axis=(1, 2)))  # fmt: skip
        rel, viol = step_violation(sys_, self.networks, self.i, self.j, s, e, self.target)
        ok = np.nonzero(valid & (viol <= 0.0))[0]
        if not len(ok):
            return
        vals = rel[ok] @ self.D.T
        best = np.argmin(vals, axis=0)
        for k in np.nonzero(vals[best, np.arange(len(self.D))] < self.value)[0]:
            self.value[k] = vals[best[k], k]
            self.s[k], self.e[k] = s[ok[best[k]]].copy(), e[ok[best[k]]].copy()

    def polish(self, pieces: PieceSearch) -> None:
        """From each direction's best member, :meth:`PieceSearch.polish` over the linear pieces
        of the two policies (a few LPs per direction); the points it finds are offered like any
        other state, so only those the real policies take into the target count."""
        for k in range(len(self.D)):
            if self.s[k] is not None:
                y = self.system.clip_state(self.s[k] + self.e[k]).reshape(-1)
                self.polish_from(pieces, y, self.D[k])

    def polish_from(self, pieces: PieceSearch, y: NDArray, c: NDArray) -> None:
        """Offer the best point for direction ``c`` of the linear pieces reached by
        :meth:`PieceSearch.polish` from the piece of measurement ``y`` (``(N * nx,)``, seen by
        both policies)."""
        _, x = pieces.polish(pieces.pattern([y, y]), c)
        if x is None:
            return
        # the LP meets its bounds to its tolerance: put the point exactly into X and the noise
        # box before it is checked (a member must be a true state of X)
        n = self.system.n_agents
        s = np.clip(x[pieces.model.s].reshape(1, n, -1), self.system.x_low, self.system.x_high)
        e = np.clip(x[pieces.model.y[0]].reshape(1, n, -1) - s, -self.system.eps, self.system.eps)
        self.offer(s, e)

    def search(self, rng: np.random.Generator, population: int = 32, iters: int = 25) -> None:
        """Local search from each direction's best member (directions without one are skipped)."""
        sys_, i, j = self.system, self.i, self.j
        ks = [k for k in range(len(self.D)) if self.s[k] is not None]
        if not ks:
            return
        s = np.concatenate([np.repeat(self.s[k][None], population, 0) for k in ks])
        e = np.concatenate([np.repeat(self.e[k][None], population, 0) for k in ks])
        c = np.repeat(self.D[ks], population, axis=0)
        rel, viol = step_violation(sys_, self.networks, i, j, s, e, self.target)
        score = np.sum(rel * c, axis=1) + 10.0 * viol
        for it in range(iters):
            step = 0.3 * (0.02 / 0.3) ** (it / max(1, iters - 1))
            s2, e2 = s.copy(), e.copy()
            for a in (i, j):
                s2[:, a, :2] += rng.normal(scale=step, size=(len(s), 2))
                e2[:, a] += rng.normal(scale=step, size=e2[:, a].shape) * sys_.eps[a]
            s2 = np.clip(s2, sys_.x_low, sys_.x_high)
            e2 = np.clip(e2, -sys_.eps, sys_.eps)
            rel2, viol2 = step_violation(sys_, self.networks, i, j, s2, e2, self.target)
            score2 = np.sum(rel2 * c, axis=1) + 10.0 * viol2
            better = score2 < score
            s[better], e[better], score[better] = s2[better], e2[better], score2[better]
            self.offer(s2[better], e2[better])


def member_pieces(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> PieceSearch | None:
    """The linear pieces of the pair's exact model (interval bounds, no next-state rows), with
    one measurement for both policies as :class:`Members` steps them (a member of that is a
    member for independent measurements too), and the target shrunk by ``1e-5`` so that its
    points survive the check with the real policies, with each measurement in the true ``eps``
    box (``None``: no state of X reaches it)."""
    shared = replace(system, measurement="shared")
    region = full_region(shared, i, j, target)
    if region is None:
        return None
    bounds = interval_pair_bounds(shared, networks, i, j, region)
    model = PairModel(shared, networks, i, j, target, bounds, region=region)
    return PieceSearch(model, target_margin=1e-5, true_noise=True)


def sample_nodes(
    system: MultiAgentSystem,
    i: int,
    j: int,
    cells: list[AgentCells],
    pi: NDArray[np.int64],
    pj: NDArray[np.int64],
    n: int,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``n`` states and errors per cell pair ``(pi, pj)`` (other agents anywhere in X)."""
    k = np.repeat(np.arange(len(pi)), n)
    s = rng.uniform(system.x_low, system.x_high, size=(len(k), system.n_agents, system.state_dim))
    e = rng.uniform(-1.0, 1.0, size=s.shape) * system.eps
    for slot, (a, c) in enumerate(((i, cells[0]), (j, cells[1]))):
        s[:, a], e[:, a] = c.sample((pi if slot == 0 else pj)[k], rng)
    return s, e
