"""Reciprocal Velocity Obstacles (van den Berg, Lin and Manocha, 2008), vectorised.

Each agent ``i`` scores a fixed set of candidate velocities ``v`` (a grid over the velocities it
can reach next step, plus its preferred velocity and standstill clipped to that set) by

    cost(v) = sum_j w / tc_j(v) + |v_pref - v|,

and takes the cheapest. ``v_pref`` points at the goal at full speed and slows down near it
(``|v_pref| = min(v_max, k |g - p|)``) so the agent stops there. ``tc_j(v)`` is the time to
collision with neighbour ``j``: the first ``t >= 0`` at which the relative position
``p_j - p_i - t (2 v - v_i - v_j)`` enters the collision polygon inflated by ``margin`` (the
reciprocal velocity obstacle: apex ``(v_i + v_j) / 2``); ``1 / tc = 0`` when it never does. A static
agent does not reciprocate, so against it the velocity obstacle is the plain one (``v - v_j``). A
pair already inside the inflated polygon scores each candidate by how fast it leaves through the
nearest facet (not through the other agent). Passing close to a neighbour on its right side (j
on i's right) costs ``side_bias * w / t`` more (``t`` the time of closest approach), so
mirror-symmetric pairs do not pick mirrored sides (the reciprocal dance) but both keep right.
The candidates are kept inside the position domain.

Positions and velocities come from the agent's own (noisy) observation. Single integrators output
the chosen velocity as the control; double integrators the velocity change ``(v_new - v) / dt``,
with ``v_new`` kept inside ``v + dt U`` and the velocity domain. Everything is array maths over the
batch, the agents, their neighbours and the candidates; the batch is processed in chunks to bound
memory.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rebar_env.experts.base import Expert
from rebar_env.geometry import Polygon
from rebar_env.scenarios import Scenario

__all__ = ["RVOExpert"]

_INSIDE_TC = 1e-3  # the time to collision charged to a pair that already overlaps
_MAX_CHUNK_ELEMENTS = 262_144  # elements of one (chunk, M, J, K) array
_MAX_ESCAPE = 1e3  # the escape time charged to a candidate that does not leave


class RVOExpert(Expert):
    """RVO over a fixed candidate grid; deterministic, vectorised over batch and agents.

    :param scenario: the scenario (system, goals, static agents).
    :param weight: ``w``, the weight of ``1 / time_to_collision`` in the cost (a length).
    :param margin: inflation of the collision polygon; default :meth:`default_margin` (the
        relative-position noise plus, for double integrators, the braking distance).
    :param grid: candidates per axis of the reachable-velocity box (``grid**2`` in all).
    :param approach_gain: ``k`` in ``|v_pref| = min(v_max, k |g - p|)`` as a fraction of the
        deadbeat gain (``1 / g`` for single, ``1 / dt`` for double integrators).
    :param side_bias: weight of the keep-right penalty for candidates that pass close to a
        neighbour with the neighbour on the right (so pairs agree on a side).
    """

    name = "rvo"

    def __init__(
        self,
        scenario: Scenario,
        weight: float = 2.0,
        margin: float | None = None,
        grid: int = 11,
        approach_gain: float = 0.5,
        side_bias: float = 0.5,
    ) -> None:
        super().__init__(scenario)
        if not np.isfinite(weight) or weight < 0:
            raise ValueError(f"weight: must be >= 0, got {weight!r}")
        if margin is None:
            margin = self.default_margin()
        if not np.isfinite(margin) or margin < 0:
            raise ValueError(f"margin: must be >= 0, got {margin!r}")
        if int(grid) != grid or grid < 2:
            raise ValueError(f"grid: need a whole number >= 2, got {grid!r}")
        if not np.isfinite(approach_gain) or not 0 < approach_gain <= 1:
            raise ValueError(f"approach_gain: must be in (0, 1], got {approach_gain!r}")
        self.weight = float(weight)
        self.margin = float(margin)
        self.approach_gain = float(approach_gain)
        if not np.isfinite(side_bias) or side_bias < 0:
            raise ValueError(f"side_bias: must be >= 0, got {side_bias!r}")
        self.side_bias = float(side_bias)
        s = np.linspace(0.0, 1.0, int(grid))
        gx, gy = np.meshgrid(s, s, indexing="ij")
        self._grid = np.stack([gx.ravel(), gy.ravel()], axis=1)  # (K0, 2) in [0, 1]^2
        poly = self.system.collision
        self._H = poly.H  # (F, 2)
        self._h = poly.d + self.margin * np.linalg.norm(poly.H, axis=1)  # inflated offsets
        inflated = Polygon(self._H, self._h)
        self._near = float(np.max(np.linalg.norm(inflated.vertices, axis=1))) + 0.5 * float(
            np.max(np.linalg.norm(poly.vertices, axis=1))
        )
        n = self.n_agents
        self._neighbours = np.array([[j for j in range(n) if j != i] for i in range(n)])
        # preferred speed: the largest speed every direction allows
        sys = self.system
        vdom = np.minimum(-sys.x_low[:, 2:], sys.x_high[:, 2:]).min(axis=1)
        ulim = self.integrators.gain * np.minimum(-sys.u_low, sys.u_high).min(axis=1)
        self._v_max = np.where(self.integrators.double, vdom, np.minimum(vdom, ulim))
        self._v_max = np.maximum(self._v_max, 0.0)

    def default_margin(self) -> float:
        """Noise plus braking: ``2 max eps_p`` (two agents' position errors add up in their
        relative position) plus, for double integrators, the braking distance
        ``v_max^2 / (2 u_max)`` the velocity model ignores; at least 0.05."""
        sys = self.system
        noise = 2.0 * float(np.max(sys.eps[:, :2]))
        vdom = np.max(np.maximum(-sys.x_low[:, 2:], sys.x_high[:, 2:]), axis=1)
        umin = np.min(np.minimum(-sys.u_low, sys.u_high), axis=1)
        brake = np.where(self.integrators.double, vdom**2 / (2.0 * np.maximum(umin, 1e-9)), 0.0)
        return max(0.05, noise + float(np.max(brake)))

    def preferred_velocity(
        self, agents: NDArray[np.intp], p: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Toward the goal at ``v_max``, slowing to ``k |g - p|`` near it: ``(B, M, 2)``.

        :param agents: ``(M,)`` agent indices.
        :param p: ``(B, M, 2)`` their measured positions.
        """
        e = self.scenario.goals[agents] - p
        dist = np.linalg.norm(e, axis=-1, keepdims=True)
        k = self.approach_gain / self.integrators.gain[agents][:, None]
        vmax = self._v_max[agents][:, None]
        scale = np.minimum(k, vmax / np.maximum(dist, 1e-12))
        return e * scale

    def _stay_in_domain(self, agents, p, v, lo, hi):
        """Narrow the velocity box so the next (true) position stays in the position domain."""
        sys = self.system
        p_lo = sys.x_low[agents, :2] + sys.eps[agents, :2]
        p_hi = sys.x_high[agents, :2] - sys.eps[agents, :2]
        mid = 0.5 * (sys.x_low[agents, :2] + sys.x_high[agents, :2])
        p_lo, p_hi = np.minimum(p_lo, mid), np.maximum(p_hi, mid)
        model = self.integrators
        g = model.gain[agents][:, None]
        double = model.double[agents][:, None]
        # single: p' = p + v_new; double: p' = p + dt (v + v_new) / 2
        q_lo = np.where(double, 2.0 * (p_lo - p) / g - v, p_lo - p)
        q_hi = np.where(double, 2.0 * (p_hi - p) / g - v, p_hi - p)
        return np.clip(q_lo, lo, hi), np.clip(q_hi, lo, hi)

    def _side_penalty(self, alpha, beta, cand, rel):
        """``side_bias * w / t`` for candidates passing within ``near`` of j on its right side.

        ``w = alpha v - beta`` moves i relative to j (``rel = p_j - p_i``); ``t`` is the time of
        closest approach, ``near`` the circumradius of the inflated polygon plus half that of
        the collision polygon.
        """
        if self.side_bias == 0.0:
            return 0.0
        al = alpha[..., None]  # (M, J, 1)
        cx, cy = cand[..., None, :, 0], cand[..., None, :, 1]  # (B, M, 1, K)
        rx, ry = rel[..., 0, None], rel[..., 1, None]  # (B, M, J, 1)
        bx, by = beta[..., 0, None], beta[..., 1, None]
        wx, wy = al * cx - bx, al * cy - by  # (B, M, J, K)
        cross = wx * ry - wy * rx  # > 0: j on i's left (i keeps right)
        dw = wx * rx + wy * ry
        ww = np.maximum(wx * wx + wy * wy, 1e-12)
        t_ca = dw / ww
        dist2 = rx * rx + ry * ry - dw * t_ca  # |rel - t w|^2 at the closest approach
        near = (t_ca > 0) & (dist2 < self._near**2) & (cross < 0)
        return np.where(near, self.side_bias * self.weight / np.maximum(t_ca, _INSIDE_TC), 0.0)

    def _controls(self, agents: NDArray[np.intp], obs: NDArray[np.float64]) -> NDArray[np.float64]:
        b = obs.shape[0]
        m = agents.size
        k = self._grid.shape[0] + 2
        per_sample = m * max(self.n_agents - 1, 1) * k
        chunk = max(1, _MAX_CHUNK_ELEMENTS // per_sample)
        if b <= chunk:
            return self._controls_chunk(agents, obs)
        return np.concatenate(
            [self._controls_chunk(agents, obs[s : s + chunk]) for s in range(0, b, chunk)]
        )

    def _controls_chunk(
        self, agents: NDArray[np.intp], obs: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        states = self.states(obs)  # (B, M, N, 4)
        mi = np.arange(agents.size)
        own = states[:, mi, agents]  # (B, M, 4)
        p_i, v_i = own[..., :2], own[..., 2:]
        nb = self._neighbours[agents]  # (M, J)
        other = states[:, mi[:, None], nb]  # (B, M, J, 4)
        p_j, v_j = other[..., :2], other[..., 2:]

        # candidates: a grid over the reachable box, plus v_pref and standstill clipped to it
        lo, hi = self.velocity_box(agents, v_i)  # (B, M, 2)
        lo, hi = self._stay_in_domain(agents, p_i, v_i, lo, hi)
        v_pref = self.preferred_velocity(agents, p_i)
        grid = lo[..., None, :] + (hi - lo)[..., None, :] * self._grid  # (B, M, K0, 2)
        extra = np.stack([np.clip(v_pref, lo, hi), np.clip(np.zeros_like(v_pref), lo, hi)], -2)
        cand = np.concatenate([grid, extra], axis=-2)  # (B, M, K, 2)

        # relative position p_j - p_i moves by -t w, w = alpha v - beta (RVO: alpha 2, beta
        # v_i + v_j; a static neighbour: alpha 1, beta v_j)
        static_j = self._static[nb]  # (M, J)
        alpha = np.where(static_j, 1.0, 2.0)
        beta = v_j + np.where(static_j[..., None], 0.0, v_i[..., None, :])  # (B, M, J, 2)
        H, h = self._H, self._h
        a = (p_j - p_i[..., None, :]) @ H.T - h  # (B, M, J, F): <= 0 on every facet = inside
        hv = cand @ H.T  # (B, M, K, F)
        hb = beta @ H.T  # (B, M, J, F)
        inside = np.all(a <= 0, axis=-1)[..., None]  # (B, M, J, 1)
        # facet f along the ray: a_f + t s_f <= 0, s_f = -H_f w = H_f beta - alpha H_f v; the ray
        # is in the polygon for t in [enter, leave]. A loop over the few facets keeps the
        # (B, M, J, K) arrays contiguous (reducing over a short last axis is slow in numpy).
        shape = hb.shape[:-1] + (hv.shape[-2],)  # (B, M, J, K)
        enter = np.zeros(shape)
        leave = np.full(shape, np.inf)
        never = np.zeros(shape, dtype=bool)
        al = alpha[..., None]  # (M, J, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            for f in range(H.shape[0]):
                s_f = hb[..., f, None] - al * hv[..., None, :, f]
                a_f = a[..., f, None]
                r_f = -a_f / s_f
                np.maximum(enter, np.where(s_f < 0, r_f, 0.0), out=enter)
                np.minimum(leave, np.where(s_f > 0, r_f, np.inf), out=leave)
                never |= (s_f == 0) & (a_f > 0)
            hits = ~never & (enter <= leave)
            penalty = np.where(hits, self.weight / np.maximum(enter, _INSIDE_TC), 0.0)
            # keep right: passing close to j on the right costs extra, which breaks the mirror
            # symmetry behind reciprocal dances (both agents of a pair pick the same side)
            penalty = penalty + self._side_penalty(alpha, beta, cand, p_j - p_i[..., None, :])
            # an overlapping pair should leave through its nearest facet (not through the other
            # agent): charge the time that takes
            near = np.argmax(a, axis=-1)  # (B, M, J)
            a_near = np.take_along_axis(a, near[..., None], axis=-1)  # (B, M, J, 1)
            h_near = H[near]  # (B, M, J, 2)
            s_near = np.einsum("bmjc,bmjc->bmj", h_near, beta)[..., None] - al * np.einsum(
                "bmjc,bmkc->bmjk", h_near, cand
            )
            escape = np.where(s_near > 0, -a_near / s_near, _MAX_ESCAPE)
        escape = np.minimum(escape, _MAX_ESCAPE)
        penalty = np.where(inside, self.weight / _INSIDE_TC * (1.0 + escape), penalty)
        cost = penalty.sum(axis=-2) + np.linalg.norm(cand - v_pref[..., None, :], axis=-1)
        best = np.argmin(cost, axis=-1)  # (B, M): the first minimum, deterministic
        v_new = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
        return self.velocity_to_control(agents, v_new, v_i)
