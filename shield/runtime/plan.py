"""Stopping plans: a joint action is applied only if, after it, every agent can still come to a
stop without any pair colliding, whatever the true state in a box known to contain it.

Two parts:

:class:`StateBox`
    A set-membership estimate of the true joint state: a box that contains it. At a reset it is
    the measurement's noise box; after each step it is the previous box pushed through the
    dynamics with the applied action (interval arithmetic), intersected with the new
    measurement's noise box (every measurement of the step, under independent noise). A
    measurement the env clipped to X bounds its component on one side only, so the estimate
    keeps bounding the true state outside X, where the measurement alone does not.
:class:`StoppingPlanner`
    A *stopping plan* from a box is a sequence of ``H`` joint actions in U after which every
    agent is at rest (its position does not change under the zero control: for a double
    integrator, velocity 0; a single integrator rests at once), such that along the plan and at
    rest every pair's relative-position box misses its collision set by a margin. The planner
    checks a given plan exactly in numpy (:meth:`StoppingPlanner.margin`), builds the cheap one
    that applies a given action and then brakes (:meth:`StoppingPlanner.braking`), and searches
    for the plan whose first action is closest to a target (an L1 MILP with one binary per
    pair, step and separating facet, :meth:`StoppingPlanner.solve`; the solver only proposes,
    :meth:`margin` decides).

Why this holds from step to step: if a plan ``(u_0, ..., u_{H-1})`` is safe from the box ``E``,
the true next state lies in the box ``E'`` of ``E`` pushed through ``u_0``, which contains the next
estimate; interval arithmetic is monotone, so the rest of the plan followed by a zero action is
safe from the next estimate (:meth:`StoppingPlanner.shift`). A shield that applies only first
actions of safe plans therefore never meets a state without one, and no pair collides, as long
as the dynamics, U and the noise bound are the system's (and up to rounding: plans are asked a
margin of :data:`PLAN_MARGIN`, a kept plan :data:`KEEP_MARGIN`; the gap covers an agent at rest
within :data:`STOP_TOL` drifting for far longer than any episode). It needs no certificate, no
backup and no domain X: the estimate bounds the true state by itself.

The rest condition is exact where the noise box leaves the rest velocity known: positions-only
noise (every shipped scenario), or single integrators. Where it is not (noise on a double
integrator's velocity), :attr:`StoppingPlanner.available` is False and no plan is ever found.
"""

from __future__ import annotations

from dataclasses import dataclass

import highspy
import numpy as np
from numpy.typing import NDArray

from rebar_env.system import POSITION, MultiAgentSystem
from shield.highs import new_highs, rowwise_model
from shield.runtime.emergency import separating_normals
from shield.runtime.kernels import box_update, centre_radius, plan_margin

__all__ = ["KEEP_MARGIN", "PLAN_MARGIN", "STOP_TOL", "StateBox", "StoppingPlanner", "brake_gain"]

PLAN_MARGIN = 1e-4
"""The distance by which a new plan's boxes must miss every collision set."""
KEEP_MARGIN = 5e-5
"""The margin a kept plan (the rest of the last step's plan) must still have."""
STOP_TOL = 1e-7
"""How far (position units per step) an agent at rest may still move; the MILP asks exact rest."""
REST_STEPS = 5
"""Zero-control steps checked after a plan: a state whose positions stay put for ``state + 1``
steps of an affine map stays put forever (its characteristic recurrence)."""
_INF = highspy.kHighsInf


def brake_gain(system: MultiAgentSystem) -> NDArray[np.float64]:
    """Per agent, the matrix ``K`` of the braking law ``u = clip(-K (A_v x + c_v), U)``: the
    control bringing the next velocity closest to 0 (least squares, ``K = pinv(B_v)``),
    ``(N, 2, 2)``."""
    return np.linalg.pinv(system.B[:, 2:4, :])


def _rounding_pad(system: MultiAgentSystem) -> float:
    """Added to every radius per step: far above float64 rounding of states within 1e6 of X."""
    scale = float(np.max(np.abs(np.concatenate([system.x_low, system.x_high]))))
    return 1e-9 * (1.0 + scale)


class StateBox:
    """The set-membership estimate of the true joint state (module docstring).

    :param system: the system (dynamics, noise radius ``eps``, the domain X the env clips to).
    """

    def __init__(self, system: MultiAgentSystem) -> None:
        self.system = system
        self.abs_a = np.abs(system.A)
        self.pad = _rounding_pad(system)
        self.lo = np.full(system.x_low.shape, -np.inf)
        self.hi = np.full(system.x_low.shape, np.inf)
        self.resets = 0  # measurements that contradicted the prediction (a model mismatch)
        n = system.n_agents
        f64 = np.ascontiguousarray
        self._zero = np.zeros((n, 2))
        self._constants = (
            f64(system.A, dtype=np.float64), f64(system.B, dtype=np.float64),
            f64(system.c, dtype=np.float64), f64(self.abs_a, dtype=np.float64), self.pad,
            f64(system.eps, dtype=np.float64), f64(system.x_low, dtype=np.float64),
            f64(system.x_high, dtype=np.float64),
        )  # fmt: skip

    def centre_radius(self, lo: NDArray, hi: NDArray) -> tuple[NDArray, NDArray]:
        """A centre and radius whose box contains ``[lo, hi]`` (the radius padded for rounding)."""
        return centre_radius(np.ascontiguousarray(lo), np.ascontiguousarray(hi), self.pad)

    def reset(self, measurements: NDArray) -> None:
        """Start from the measurements' box (an episode's first measurement): ``y +- eps``
        (padded for the rounding of ``x + e``), unbounded on the side where the env clipped
        ``y`` to X."""
        self.lo = np.full(self.system.x_low.shape, -np.inf)
        self.hi = np.full(self.system.x_low.shape, np.inf)
        self.update(self._zero, measurements)

    def update(self, u: NDArray, measurements: NDArray) -> bool:
        """Advance by the applied actions ``u`` (in U): the box of every ``A x + B u + c``, ``x``
        in the box (interval arithmetic, padded), intersected with the new measurements' box.

        :param measurements: ``(M, N, 4)`` (or ``(N, 4)``), every measurement of the step.
        :return: False when they contradict the prediction (the estimate restarts from the
            measurements; the noise or the dynamics are not the system's).
        """
        sys_ = self.system
        meas = np.ascontiguousarray(measurements, dtype=np.float64).reshape(
            (-1, *sys_.x_low.shape)
        )
        u = np.ascontiguousarray(u, dtype=np.float64)
        ok = box_update(self.lo, self.hi, u, meas, *self._constants)
        self.resets += not ok
        return bool(ok)


@dataclass(frozen=True)
class _Linear:
    """Every agent's predicted state after ``k`` steps of a plan, ``x_k = F_k x_0 + h_k + sum_l
    G_kl u_l``: ``F (K+1, N, 4, 4)``, ``G (K+1, K, N, 4, 2)``, ``h (K+1, N, 4)``."""

    F: NDArray[np.float64]
    G: NDArray[np.float64]
    h: NDArray[np.float64]


class StoppingPlanner:
    """Stopping plans of ``horizon`` joint actions for one system (module docstring).

    :param system: the system (dynamics, U, noise, the collision set).
    :param horizon: ``H``, the actions of a plan (a double integrator at ``dt = 0.5`` and
        ``|u| <= 1`` sheds 0.5 of speed per step).
    :param max_nodes: the MILP's branch-and-bound node limit (a work limit: the answer does not
        depend on the machine's load); the best plan found by then is used.
    :param time_limit: a backstop in seconds per MILP.
    """

    def __init__(
        self,
        system: MultiAgentSystem,
        horizon: int = 4,
        max_nodes: int = 200,
        time_limit: float = 2.0,
    ) -> None:
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: need a whole number >= 1, got {horizon!r}")
        self.system = system
        self.horizon = int(horizon)
        self.max_nodes = int(max_nodes)
        self.time_limit = float(time_limit)
        self.box = StateBox(system)
        n = system.n_agents
        self.n_agents = n
        self.pi, self.pj = (np.asarray(a) for a in system.pair_index)
        self.normals, self.support = separating_normals(system.collision)
        self.abs_normals = np.abs(self.normals)
        self.zero = system.clip_control(np.zeros((n, 2)))
        self._brake_gain = brake_gain(system)  # the braking law
        # rest: positions constant under the zero control for REST_STEPS steps, a linear
        # condition Q x + q = 0 on the state (rows reduced to a basis; none for single
        # integrators)
        self.rest_rows, self.available = self._rest_condition()
        self.linear = self._linear(self.horizon)
        f64 = np.ascontiguousarray
        self._kernel_args = (
            *self.box._constants[:4], self.box.pad, f64(self._brake_gain),
            f64(np.broadcast_to(system.u_low, (n, 2)), dtype=np.float64),
            f64(np.broadcast_to(system.u_high, (n, 2)), dtype=np.float64), f64(self.zero),
            self.pi.astype(np.int64), self.pj.astype(np.int64), f64(self.normals),
            f64(self.support), f64(self.abs_normals), REST_STEPS, STOP_TOL,
        )  # fmt: skip

    # -- the rest condition and the linear predictions --------------------------------------------
    def _rest_condition(self) -> tuple[list[tuple[NDArray, NDArray]], bool]:
        sys_ = self.system
        rows, ok = [], bool(np.all(self.zero == 0.0))
        for a in range(self.n_agents):
            A, c = sys_.A[a], sys_.c[a]
            power, offset, t_rows, t_rhs = np.eye(4), np.zeros(4), [], []
            for _ in range(REST_STEPS):
                offset = A @ offset + c
                power = A @ power
                t_rows.append((power - np.eye(4))[POSITION])
                t_rhs.append(offset[POSITION])
            T, t = np.vstack(t_rows), np.concatenate(t_rhs)
            u_, s, _ = np.linalg.svd(T)
            rank = int(np.sum(s > 1e-12 * max(1.0, s[0] if len(s) else 1.0)))
            basis = u_[:, :rank]
            if np.linalg.norm(t - basis @ (basis.T @ t)) > 1e-12:
                ok = False  # the constant term moves the agent whatever its state
            rows.append((basis.T @ T, basis.T @ t))
            # the noise must not make the rest uncertain: the rest rows must not see a state
            # component the box leaves unknown at rest (after H steps of the dynamics)
            radius = sys_.eps[a].copy()
            for _ in range(self.horizon):
                radius = np.abs(A) @ radius
            if rank and np.any(np.abs(basis.T @ T) @ radius > 0):
                ok = False
        return rows, ok

    def _linear(self, k_max: int) -> _Linear:
        sys_ = self.system
        n = self.n_agents
        F = np.zeros((k_max + 1, n, 4, 4))
        G = np.zeros((k_max + 1, k_max, n, 4, 2))
        h = np.zeros((k_max + 1, n, 4))
        F[0] = np.eye(4)
        for k in range(1, k_max + 1):
            F[k] = np.einsum("nij,njk->nik", sys_.A, F[k - 1])
            h[k] = np.einsum("nij,nj->ni", sys_.A, h[k - 1]) + sys_.c
            G[k, : k - 1] = np.einsum("nij,lnjk->lnik", sys_.A, G[k - 1, : k - 1])
            G[k, k - 1] = sys_.B
        return _Linear(F, G, h)

    # -- the check that decides (compiled: shield.runtime.kernels.plan_margin) ---------------
    def _run(self, lo: NDArray, hi: NDArray, plan: NDArray, brake_from: int):
        """The kernel's margin and the actions it applied (``brake_from``: braking from there)."""
        centre, radius = self.box.centre_radius(lo, hi)
        out = np.empty((self.horizon, self.n_agents, 2))
        worst = plan_margin(centre, radius, np.ascontiguousarray(plan, dtype=np.float64),
                            brake_from, *self._kernel_args, out)  # fmt: skip
        return float(worst), out

    def braking(
        self, lo: NDArray, hi: NDArray, first: NDArray
    ) -> tuple[NDArray[np.float64], float]:
        """The plan that applies ``first`` (in U) and then brakes, ``(H, N, 2)``, and its
        :meth:`margin`: each later action brings each agent's next velocity closest to 0 (least
        squares), clipped to U (0 for single integrators)."""
        plan = np.zeros((self.horizon, self.n_agents, 2))
        plan[0] = first
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return plan, -np.inf
        worst, plan = self._run(lo, hi, plan, 1)
        return plan, worst

    def stays_in_domain(self, lo: NDArray, hi: NDArray, u: NDArray) -> bool:
        """Whether every agent's next-state box (``[lo, hi]`` pushed through ``u``, in U) lies
        in the domain X. A preference, not a safety test: no rounding pad is added, so that a
        component the dynamics give exactly (a single integrator's velocity, its control at the
        bound of U) is not refused for the pad alone."""
        centre, radius = self.box.centre_radius(lo, hi)
        nxt = self.system.step(centre, u, clipped=True)
        r = np.einsum("nij,nj->ni", self.box.abs_a, radius)
        sys_ = self.system
        return bool(np.all(nxt - r >= sys_.x_low) and np.all(nxt + r <= sys_.x_high))

    def shift(self, plan: NDArray) -> NDArray[np.float64]:
        """The rest of ``plan`` after its first action, then the zero control: a plan from the
        next estimate (module docstring)."""
        return np.concatenate([plan[1:], self.zero[None]], axis=0)

    def margin(self, lo: NDArray, hi: NDArray, plan: NDArray) -> float:
        """The plan's worst margin: over its ``H`` steps and :data:`REST_STEPS` zero-control steps
        after it, the smallest distance by which a pair's relative-position box (interval
        arithmetic from the box ``[lo, hi]``, padded per step) misses its collision set; ``-inf``
        when the agents are not at rest at the end (a position moving more than
        :data:`STOP_TOL` a step), the box is unbounded, or the plan leaves U. Positive: no
        collision along the plan, nor at rest after it, for every true state in the box."""
        sys_ = self.system
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return -np.inf
        plan = np.asarray(plan, dtype=np.float64)
        if plan.shape != (self.horizon, self.n_agents, 2) or not np.isfinite(plan).all():
            return -np.inf
        if np.any(plan < sys_.u_low) or np.any(plan > sys_.u_high):
            return -np.inf
        return self._run(lo, hi, plan, -1)[0]

    # -- the MILP: a plan whose first action is closest to a target ---------------------------
    def solve(self, lo: NDArray, hi: NDArray, target: NDArray) -> NDArray[np.float64] | None:
        """A stopping plan from ``[lo, hi]`` whose first action is L1-closest to ``target``
        (the best found within the node limit), or None (none found, or none exists).

        The returned plan is only a candidate: :meth:`margin` decides whether it is safe.
        """
        if not self.available:
            return None
        sys_ = self.system
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return None
        n, H, lin = self.n_agents, self.horizon, self.linear
        centre, radius0 = self.box.centre_radius(lo, hi)
        target = sys_.clip_control(np.asarray(target, dtype=np.float64))
        n_u = H * n * 2
        u_lo = np.tile(np.broadcast_to(sys_.u_low, (n, 2)).reshape(-1), H)
        u_hi = np.tile(np.broadcast_to(sys_.u_high, (n, 2)).reshape(-1), H)

        def col(k: int, a: int, c: int) -> int:
            return (k * n + a) * 2 + c

        # radii per step (independent of the plan), centres' constant part per step
        radii, radius = [], radius0
        for _ in range(H):
            radius = np.einsum("nij,nj->ni", self.box.abs_a, radius) + self.box.pad
            radii.append(radius)
        base = np.einsum("knij,nj->kni", lin.F, centre) + lin.h  # (H+1, N, 4)
        delta = PLAN_MARGIN + 1e-5  # above the check's margin by more than HiGHS's tolerances
        rows, rows_lo, rows_hi = [], [], []
        n_d = n * 2
        cols_lo = list(u_lo) + [0.0] * n_d
        cols_hi = list(u_hi) + [_INF] * n_d
        cost = [0.0] * n_u + [1.0] * n_d
        integer = [False] * (n_u + n_d)
        for a in range(n):  # d >= |u_0 - target|
            for c in range(2):
                d = n_u + 2 * a + c
                rows += [{col(0, a, c): 1.0, d: -1.0}, {col(0, a, c): 1.0, d: 1.0}]
                rows_lo += [-_INF, target[a, c]]
                rows_hi += [target[a, c], _INF]
        g = self.normals
        # every (step, pair, facet) at once: g . (p_j - p_i) - e = const + sum coef . u, where the
        # coefficients of agent j's controls are g . G and agent i's -g . G; the risky (step,
        # pair)s, which no facet separates whatever the plan, get binaries below
        radius_k = np.stack(radii)[:, :, POSITION]  # (H, N, 2)
        rel = base[1:, self.pj][..., POSITION] - base[1:, self.pi][..., POSITION]  # (H, P, 2)
        rad = radius_k[:, self.pi] + radius_k[:, self.pj]
        const_all = rel @ g.T - self.support - rad @ self.abs_normals.T  # (H, P, F)
        gG = np.einsum("fd,klndc->klnfc", g, lin.G[1:, :, :, POSITION, :])  # (H, H, N, F, 2)
        ulo_a = np.broadcast_to(sys_.u_low, (n, 2))[None, None, :, None, :]
        uhi_a = np.broadcast_to(sys_.u_high, (n, 2))[None, None, :, None, :]
        g_lo, g_hi = np.minimum(gG * ulo_a, gG * uhi_a), np.maximum(gG * ulo_a, gG * uhi_a)
        # min / max over U of each agent's share, summed over the plan's steps: (H, N, F)
        share_min, share_max = g_lo.sum(axis=(1, 4)), g_hi.sum(axis=(1, 4))
        # agent i enters with the opposite sign: min of -x is -max of x
        low_all = const_all + share_min[:, self.pj] - share_max[:, self.pi]
        high_all = const_all + share_max[:, self.pj] - share_min[:, self.pi]
        risky = ~np.any(low_all >= delta, axis=2)  # (H, P)
        if np.any(risky & ~np.any(high_all >= delta, axis=2)):
            return None  # no plan keeps some pair apart at some step
        for k0, p in zip(*np.nonzero(risky), strict=True):
            k = int(k0) + 1
            i, j = int(self.pi[p]), int(self.pj[p])
            const, low = const_all[k0, p], low_all[k0, p]
            coef = {}
            for l_ in range(k):
                for c in range(2):
                    coef[col(l_, j, c)] = gG[k0, l_, j, :, c]
                    coef[col(l_, i, c)] = -gG[k0, l_, i, :, c]
            usable = np.nonzero(high_all[k0, p] >= delta)[0]
            zs = []
            for f in usable:
                z = len(cols_lo)
                cols_lo.append(0.0)
                cols_hi.append(1.0)
                cost.append(0.0)
                integer.append(True)
                zs.append(z)
                big = delta - low[f]
                entries = {key: float(v[f]) for key, v in coef.items() if v[f] != 0.0}
                entries[z] = -big
                rows.append(entries)  # g.c - e >= delta - big (1 - z)
                rows_lo.append(delta - const[f] - big)
                rows_hi.append(_INF)
            rows.append(dict.fromkeys(zs, 1.0))
            rows_lo.append(1.0)
            rows_hi.append(_INF)
        for a, (Q, q) in enumerate(self.rest_rows):  # Q x_H + q = 0
            for row, rhs in zip(Q, q, strict=True):
                entries: dict[int, float] = {}
                for l_ in range(H):
                    w = row @ lin.G[H, l_, a]  # (2,)
                    for c in range(2):
                        if w[c] != 0.0:
                            entries[col(l_, a, c)] = float(w[c])
                value = -float(row @ base[H, a]) - float(rhs)
                if not entries:
                    if abs(value) > 1e-9:
                        return None
                    continue
                rows.append(entries)
                rows_lo.append(value)
                rows_hi.append(value)
        h = new_highs(time_limit=self.time_limit, mip_max_nodes=self.max_nodes,
                      mip_rel_gap=1e-4)  # fmt: skip
        h.passModel(rowwise_model(cols_lo, cols_hi, rows, rows_lo, rows_hi, cost=cost,
                                  integer=integer))  # fmt: skip
        h.run()
        if h.getInfo().primal_solution_status != highspy.kSolutionStatusFeasible:
            return None
        x = np.asarray(h.getSolution().col_value, dtype=np.float64)[:n_u]
        plan = np.clip(x.reshape(H, n, 2), sys_.u_low, sys_.u_high)
        return self._polish(lo, hi, plan)

    def _polish(self, lo: NDArray, hi: NDArray, plan: NDArray) -> NDArray[np.float64]:
        """Replace the plan's last action by the braking law where that brings the agents to rest
        exactly (the MILP's rest equations hold only to its tolerances)."""
        last = self._run(lo, hi, plan, self.horizon - 1)[1][-1]
        close = np.all(np.abs(last - plan[-1]) <= 1e-5, axis=1)
        plan = plan.copy()
        plan[-1][close] = last[close]
        return plan
