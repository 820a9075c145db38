"""The shield's decision when no certified option is left: the joint action that keeps every pair's
predicted next relative positions out of its collision set with the largest margin.

At a state whose true value lies in the measurement's noise box, agent ``n``'s next state is
``A_n s_n + B_n u_n + c_n``, so pair ``p = (i, j)``'s next relative position lies in the box of
centre ``c_p(u) = q_p + B_j u_j - B_i u_i`` (positions; ``q_p`` from the measurement) and
half-widths ``r_p`` (the noise pushed through ``A``). That box misses the collision polygon ``C``
exactly when its centre lies outside ``C + box(r_p)`` (a Minkowski sum, a convex polygon whose
facets are ``C``'s own and the four axes), i.e. when some facet ``f`` of it has
``g_f . c_p(u) > e_pf``. The *margin* of ``u`` for the pair is ``max_f (g_f . c_p(u) - e_pf)``
(unit normals ``g``: a distance), positive exactly when the pair is sure not to collide at the
next step; the margin of a joint action is the smallest over the pairs.

:meth:`EmergencySearch.best` maximises that margin over ``U`` exactly: a small MILP (HiGHS) with
the joint control, the margin and one binary per (pair, facet) choosing the facet that
separates each pair, over the pairs that some control could bring into collision (the others
are safe whatever the agents do). Optionally every agent's next-state box must also stay in the
domain X (then the certificate can take over again). Whatever the solver returns is only a
candidate: :meth:`EmergencySearch.margins` recomputes the margin of the applied action in numpy,
and only that decides whether the action is called safe.
"""

from __future__ import annotations

from dataclasses import dataclass

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import POSITION, MultiAgentSystem
from shield.highs import new_highs, rowwise_model

__all__ = ["EmergencySearch", "SearchResult", "separating_normals"]

_INF = highspy.kHighsInf
SAFE_MARGIN = 1e-9
"""A margin above this is a predicted miss (the test's own rounding is far below it)."""


def separating_normals(collision: Polygon) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The unit facet normals ``g_f`` of ``C + box(r)`` for any radius ``r`` (``C``'s own facets
    and the four axes, duplicates dropped) and ``C``'s support ``max_{x in C} g_f . x`` along each.

    A box of centre ``c`` and half-widths ``r`` misses ``C`` exactly when some ``f`` has
    ``g_f . c > support_f + |g_f| . r``.

    :return: ``(F, 2)`` normals and ``(F,)`` supports.
    """
    norms = np.linalg.norm(collision.H, axis=1)
    axes = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    g = np.vstack([collision.H / norms[:, None], axes])
    # drop duplicate normals (a box's facets are the axes)
    keep = [k for k in range(len(g)) if not any(np.allclose(g[k], g[m]) for m in range(k))]
    support = np.concatenate([collision.d / norms, np.max(collision.vertices @ axes.T, axis=0)])
    return g[keep], support[keep]


@dataclass(frozen=True)
class SearchResult:
    """What :meth:`EmergencySearch.best` found.

    :param u: ``(N, 2)`` the best joint action found (in U).
    :param bound: the search's upper bound on the best margin over U (``+inf``: none proved);
        when it is ``<= 0``, no joint action in U keeps every pair's predicted box out of its
        collision set (up to HiGHS's tolerances).
    :param status: HiGHS's model status (``"Optimal"``, ``"Time limit reached"``...).
    """

    u: NDArray[np.float64]
    bound: float
    status: str


class EmergencySearch:
    """The max-margin joint action for the pairs of one system (see the module docstring).

    :param system: the system (dynamics, U, X, the collision set, the noise).
    :param time_limit: seconds per search (a stopped search returns its best point and bound).
    """

    def __init__(self, system: MultiAgentSystem, time_limit: float = 0.2) -> None:
        self.system = system
        self.time_limit = float(time_limit)
        n = system.n_agents
        self.pi, self.pj = (np.asarray(a) for a in system.pair_index)
        a_pos = np.abs(system.A[:, POSITION, :])
        growth = np.einsum("nij,nj->ni", a_pos, system.eps)  # next-position radius per agent
        self.radius = growth[self.pi] + growth[self.pj]  # (P, 2)
        self.state_radius = np.einsum("nij,nj->ni", np.abs(system.A), system.eps)  # (N, 4)
        self.normals, support = separating_normals(system.collision)  # (F, 2), (F,)
        # e_pf = max over C + box(r_p) of g_f . x = support_f + |g_f| . r_p
        self.offsets = support[None, :] + self.radius @ np.abs(self.normals).T  # (P, F)
        self.b_pos = system.B[:, POSITION, :]  # (N, 2, 2)
        self.n_agents = n

    # -- numpy ------------------------------------------------------------------------------------
    def centers(self, y: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The predicted next relative positions ``c_p(u)`` of every pair, ``(P, 2)``.

        :param y: the measurement ``(N, 4)`` (the centre of the noise box).
        :param u: the joint action ``(N, 2)`` (clipped to U here).
        """
        return self.system.relative_positions(self.system.step(y, u))

    def margins(self, y: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per pair, the margin of ``u``: ``max_f (g_f . c_p(u) - e_pf)``, ``(P,)``."""
        c = self.centers(y, u)
        return np.max(c @ self.normals.T - self.offsets, axis=1)

    def in_domain(self, y: NDArray[np.float64], u: NDArray[np.float64]) -> bool:
        """Whether every agent's predicted next-state box (the noise of ``y`` pushed through the
        dynamics) lies in X."""
        nxt = self.system.step(y, u)
        sys_ = self.system
        return bool(np.all((nxt - self.state_radius >= sys_.x_low)
                           & (nxt + self.state_radius <= sys_.x_high)))  # fmt: skip

    # -- the MILP ---------------------------------------------------------------------------------
    def best(self, y: NDArray[np.float64], *, stay_in_domain: bool = False) -> SearchResult | None:
        """The joint action of largest margin over U (``None``: no feasible model, e.g. no control
        keeps every agent in X when ``stay_in_domain``).

        :param y: the measurement ``(N, 4)``.
        :param stay_in_domain: also keep every agent's next-state box in X.
        """
        sys_ = self.system
        n, g = self.n_agents, self.normals
        # centre = q + B_j u_j - B_i u_i, with q the centre at u = 0 (A y + c, not clipped)
        q = sys_.relative_positions(sys_.step(y, np.zeros((n, 2)), clipped=True))
        lo, hi = sys_.u_low, sys_.u_high
        # coefficients of g_f . centre in u_i and u_j: (P, F, 2) each
        coef_j = np.einsum("fk,pkc->pfc", g, self.b_pos[self.pj])
        coef_i = -np.einsum("fk,pkc->pfc", g, self.b_pos[self.pi])
        base = q @ g.T - self.offsets  # (P, F): the margin terms at u = 0

        def extreme(coef, agents, sense):
            pick = np.where(coef * sense > 0, hi[agents][:, None, :], lo[agents][:, None, :])
            return np.sum(coef * pick, axis=2)

        m_min = base + extreme(coef_j, self.pj, -1) + extreme(coef_i, self.pi, -1)  # min over U
        m_max = base + extreme(coef_j, self.pj, 1) + extreme(coef_i, self.pi, 1)
        risky = np.nonzero(~np.any(m_min > SAFE_MARGIN, axis=1))[0]
        if not len(risky):
            u0 = np.clip(np.zeros((n, 2)), lo, hi)
            return SearchResult(u0, np.inf, "no pair at risk")
        t_hi = float(np.min(np.max(m_max[risky], axis=1)))
        t_lo = float(np.min(np.max(m_min[risky], axis=1))) - 1.0
        n_f = len(g)
        n_u = 2 * n
        cols_lo = np.concatenate([lo.reshape(-1), [t_lo], np.zeros(len(risky) * n_f)])
        cols_hi = np.concatenate([hi.reshape(-1), [t_hi], np.ones(len(risky) * n_f)])
        cost = np.zeros(len(cols_lo))
        cost[n_u] = -1.0  # maximise t
        rows_lo, rows_hi, rows = [], [], []
        for r, p in enumerate(risky):
            i, j = int(self.pi[p]), int(self.pj[p])
            for f in range(n_f):
                # g.c - e - t + M z >= M - ... : g.(B_j u_j - B_i u_i) - t - M z >= -base - M
                big = t_hi - m_min[p, f]
                z = n_u + 1 + r * n_f + f
                entries = {2 * j: coef_j[p, f, 0], 2 * j + 1: coef_j[p, f, 1]}
                entries[2 * i] = entries.get(2 * i, 0.0) + coef_i[p, f, 0]
                entries[2 * i + 1] = entries.get(2 * i + 1, 0.0) + coef_i[p, f, 1]
                entries[n_u] = -1.0
                entries[z] = -big
                rows.append(entries)
                rows_lo.append(-base[p, f] - big)
                rows_hi.append(_INF)
            rows.append({n_u + 1 + r * n_f + f: 1.0 for f in range(n_f)})  # one facet per pair
            rows_lo.append(1.0)
            rows_hi.append(_INF)
        if stay_in_domain:
            nxt0 = sys_.step(y, np.zeros((n, 2)), clipped=True)  # A y + c
            for a in range(n):
                for s in range(sys_.state_dim):
                    b = sys_.B[a, s]
                    if not np.any(b):
                        continue
                    rows.append({2 * a: b[0], 2 * a + 1: b[1]})
                    rows_lo.append(sys_.x_low[a, s] + self.state_radius[a, s] - nxt0[a, s])
                    rows_hi.append(sys_.x_high[a, s] - self.state_radius[a, s] - nxt0[a, s])
        h = new_highs(time_limit=self.time_limit, mip_rel_gap=1e-6, mip_abs_gap=1e-9)
        integer = [False] * (n_u + 1) + [True] * (len(risky) * n_f)
        lp = rowwise_model(cols_lo, cols_hi, rows, rows_lo, rows_hi, cost=cost, integer=integer)
        h.passModel(lp)
        h.run()
        status = h.modelStatusToString(h.getModelStatus())
        info = h.getInfo()
        if info.primal_solution_status != highspy.kSolutionStatusFeasible:
            return None
        x = np.asarray(h.getSolution().col_value, dtype=np.float64)
        u = np.clip(x[:n_u].reshape(n, 2), lo, hi)
        bound = -float(info.mip_dual_bound)  # the MILP minimises -t
        return SearchResult(u, bound if np.isfinite(bound) else np.inf, status)
