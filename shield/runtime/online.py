"""The online check: is the uncertain current state certified collision-free at the next step?

For each pair ``(i, j)`` the measured relative position ``m = y_j - y_i`` is uncertain within the
box ``|Delta - m| <= eps_i + eps_j`` (positions), or within a user polytope ``A Delta <= b``. The
pair is *certified* when that set misses the pair's RBPOA ``{Delta : c_k . Delta >= o_k}``: the
true relative position is then outside the over-approximated backprojection set, so under the
verified policies the pair cannot be in the collision set at the next step (the paper's online LP,
eq. (online)). Steps ``k = 1..tau`` of a multi-step certificate are checked the same way.

Two backends give the same answer:

``exact`` (default)
    A separating-axis test on arrays over all states, pairs and facets at once. Two convex
    polygons are disjoint iff one of their facet normals separates them; the normals are the RBPOA
    directions (tested against the box's support) and the box axes (tested against the RBPOA's
    extents, precomputed once per pair). The runtime shield's check of one state per step,
    :meth:`OnlineChecker.check_one`, runs the same test in one compiled loop
    (:mod:`shield.runtime.kernels`).
``highs``
    The LP itself, one reusable HiGHS model per pair and step (built once; only the column
    bounds change per query); infeasible means certified.

Both are conservative at the solver's tolerance: a set that comes within ``tol`` (1e-7, HiGHS's
primal feasibility tolerance) of the RBPOA is *not* certified.

The certificate assumes the true joint state lies in the domain X and measurements are clipped to
X; a measurement whose uncertainty box is not strictly inside X (for any agent, since every
policy sees the whole joint state) says nothing about the true state, so such states are reported
``outside_domain`` and not certified unless ``assume_in_domain=True``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import POSITION, MultiAgentSystem
from shield.certificate import Certificate, PairSets

__all__ = ["BACKENDS", "BoxTester", "CheckResult", "OnlineChecker", "PairSets"]

BACKENDS = ("exact", "highs")
_AXES = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
DEFAULT_TOL = 1e-7


@dataclass(frozen=True)
class CheckResult:
    """Outcome of :meth:`OnlineChecker.check` for ``B`` states and ``P`` pairs.

    :param certified: ``(B, P)``, the pair cannot collide at the next ``steps`` steps under the
        verified policies (its uncertainty set misses the RBPOA of every step up to ``steps``).
    :param outside_domain: ``(B, P)``, the uncertainty box leaves X: nothing is claimed.
    :param intersects: ``(B, P)``, the uncertainty set meets an RBPOA (not certified).
    :param pairs: the pair list, in column order.
    :param seconds: wall time of the check.
    """

    certified: NDArray[np.bool_]
    outside_domain: NDArray[np.bool_]
    intersects: NDArray[np.bool_]
    pairs: list[tuple[int, int]]
    seconds: float

    @property
    def status(self) -> NDArray[np.str_]:
        """``(B, P)`` strings: ``"certified"``, ``"not_certified"`` or ``"outside_domain"``."""
        out = np.where(self.certified, "certified", "not_certified")
        return np.where(self.outside_domain, "outside_domain", out)


class OnlineChecker:
    """Certify uncertain joint states against a set of per-pair RBPOAs.

    :param system: the system the RBPOAs were computed for (noise radii, domain, agent count).
    :param pair_sets: one :class:`~shield.certificate.PairSets` per verified pair (any subset of
        the pairs).
    :param tol: conservative margin: a set closer than ``tol`` to an RBPOA is not certified.
    """

    @classmethod
    def from_certificate(cls, certificate: Certificate, tol: float = DEFAULT_TOL) -> OnlineChecker:
        """The check over every pair of ``certificate`` (:meth:`Certificate.pair_sets`)."""
        return cls(certificate.system, certificate.pair_sets(), tol=tol)

    def __init__(
        self,
        system: MultiAgentSystem,
        pair_sets: Sequence[PairSets],
        tol: float = DEFAULT_TOL,
    ) -> None:
        if not pair_sets:
            raise ValueError("pair_sets: need at least one verified pair")
        steps = {len(p.offsets) for p in pair_sets}
        if len(steps) != 1:
            raise ValueError(f"pair_sets: every pair needs the same number of steps, got {steps}")
        self.system = system
        self.tol = float(tol)
        self.pairs: list[tuple[int, int]] = [tuple(map(int, p.agents)) for p in pair_sets]
        for i, j in self.pairs:
            if not (0 <= i < j < system.n_agents):
                raise ValueError(f"pair_sets: bad pair ({i}, {j}) for {system.n_agents} agents")
        self.n_steps = steps.pop()
        self._pi = np.array([p[0] for p in self.pairs])
        self._pj = np.array([p[1] for p in self.pairs])
        self._pair_sets = list(pair_sets)
        k_max = max(len(d) for p in pair_sets for d in p.directions)
        n_pairs = len(pair_sets)
        # Padded arrays (steps, P, K + 4): padding facets have offset -inf and never separate;
        # the last four facets are the box axes with the RBPOA's extents as offsets, so the
        # separating-axis test is one facet test (the box's normals are the axes).
        n_facets = k_max + 4
        self._dirs = np.zeros((self.n_steps, n_pairs, n_facets, 2))
        self._dirs[..., 0] = 1.0
        self._dirs[..., k_max:, :] = _AXES
        self._offs = np.full((self.n_steps, n_pairs, n_facets), -np.inf)
        self._empty = np.zeros((self.n_steps, n_pairs), dtype=bool)
        for p, sets in enumerate(pair_sets):
            for s in range(self.n_steps):
                d = np.asarray(sets.directions[s], dtype=np.float64).reshape(-1, 2)
                o = np.asarray(sets.offsets[s], dtype=np.float64).reshape(-1)
                if d.shape[0] != o.shape[0]:
                    raise ValueError(
                        f"pair {sets.agents} step {s + 1}: {d.shape[0]} directions but "
                        f"{o.shape[0]} offsets"
                    )
                if np.any(np.isnan(o)) or np.any(o == np.inf):
                    raise ValueError(f"pair {sets.agents} step {s + 1}: offsets must be < inf")
                self._dirs[s, p, : len(d)] = d
                self._offs[s, p, : len(o)] = o
                self._empty[s, p] = bool(sets.empty[s])
                if sets.empty[s]:
                    self._offs[s, p, k_max] = np.inf  # nothing to meet: always separated
                else:
                    self._offs[s, p, k_max:] = _rbpoa_support(d, o, _AXES)
        self._abs_dirs = np.abs(self._dirs)
        self._dx, self._dy = self._dirs[..., 0], self._dirs[..., 1]  # (steps, P, K)
        eps_pos = system.eps[:, POSITION]
        self._radius = eps_pos[self._pi] + eps_pos[self._pj]  # (P, 2)
        self._facet_threshold = self._thresholds(self._radius)
        # the single-state path as one batched product per pair: (P, 2) @ (P, 2, steps * K)
        n_steps_, n_pairs_, n_facets_ = self._offs.shape
        self._dirs_pt = np.ascontiguousarray(
            np.transpose(self._dirs, (1, 3, 0, 2)).reshape(n_pairs_, 2, n_steps_ * n_facets_)
        )
        self._threshold_pt = np.ascontiguousarray(
            np.transpose(self._facet_threshold, (1, 0, 2)).reshape(n_pairs_, -1)
        )
        self._threshold_cache: dict[bytes, NDArray[np.float64]] = {}
        lo, hi, strict = _domain_test(system)
        # one strict test for both kinds: a non-strict bound moves out by one float
        self._open_lo = np.ascontiguousarray(np.where(strict, lo, np.nextafter(lo, -np.inf)))
        self._open_hi = np.ascontiguousarray(np.where(strict, hi, np.nextafter(hi, np.inf)))
        self._pi64 = self._pi.astype(np.int64)  # the kernels' index type
        self._pj64 = self._pj.astype(np.int64)
        from shield.runtime.kernels import (
            check_state,  # numba: imported (and compiled) when first used
        )

        self._check_state = check_state
        self._highs: dict[tuple[int, int], object] = {}

    # -- public -------------------------------------------------------------------------------
    def check(
        self,
        y: ArrayLike,
        *,
        steps: int = 1,
        backend: str = "exact",
        assume_in_domain: bool = False,
    ) -> CheckResult:
        """Check measured joint states.

        :param y: measured joint state ``(N*4,)`` or a batch ``(B, N*4)`` (or ``(B, N, 4)``).
        :param steps: how many steps ahead to certify (at most the certificate's horizon).
        :param backend: ``"exact"`` (vectorised separating axes) or ``"highs"`` (the LP).
        :param assume_in_domain: trust that the true state is in X even when the uncertainty box
            around the measurement reaches the boundary of X.
        :return: a :class:`CheckResult` with ``(B, P)`` arrays (``B = 1`` for a single state).
        """
        start = time.perf_counter()
        x = self._as_states(y)
        if not 1 <= steps <= self.n_steps:
            raise ValueError(f"steps: must be in 1..{self.n_steps}, got {steps}")
        center = x[:, self._pj, POSITION] - x[:, self._pi, POSITION]  # (B, P, 2)
        if backend == "exact":
            hits = self._intersects_exact(center, steps)
        elif backend == "highs":
            hits = self._intersects_highs(center, steps)
        else:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if assume_in_domain:
            outside = np.zeros_like(hits)
        else:
            inside = (x > self._open_lo) & (x < self._open_hi)
            joint_ok = inside.reshape(inside.shape[0], -1).all(axis=1)
            outside = np.repeat(~joint_ok[:, None], len(self.pairs), axis=1)
        certified = ~hits & ~outside
        return CheckResult(certified, outside, hits, list(self.pairs), time.perf_counter() - start)

    def check_one(
        self, x: NDArray[np.float64], *, steps: int = 1, assume_in_domain: bool = False
    ) -> tuple[NDArray[np.bool_], bool]:
        """The exact check of one measured joint state ``x`` of shape ``(N, 4)``, without the
        conversions and bookkeeping of :meth:`check` (the runtime shield's hot path: one
        compiled loop, :func:`shield.runtime.kernels.check_state`).

        :param x: C-contiguous float64.
        :return: ``(certified (P,), outside_domain)``.
        :raises ValueError: ``x`` is not ``(N, 4)`` or ``steps`` not in ``1..n_steps`` (the
            compiled loop does not check its indices).
        """
        if x.shape != self._open_lo.shape or not 1 <= steps <= self.n_steps:
            raise ValueError(
                f"check_one: x must be {self._open_lo.shape} (got {x.shape}) and steps in "
                f"1..{self.n_steps} (got {steps})"
            )
        certified = np.empty(len(self.pairs), dtype=bool)
        outside = self._check_state(
            x, self._open_lo, self._open_hi, self._pi64, self._pj64, self._dirs_pt,
            self._threshold_pt, steps, self._offs.shape[2], assume_in_domain, certified,
        )  # fmt: skip
        return certified, outside

    def check_polytope(self, pair: int, A: ArrayLike, b: ArrayLike, *, steps: int = 1) -> bool:
        """Whether the polytope ``A Delta <= b`` (an estimator's uncertainty set for the relative
        position of pair number ``pair``) misses the pair's RBPOAs up to ``steps`` (exact test).

        :raises ValueError: when the polytope is empty or unbounded.
        """
        poly = Polygon(np.asarray(A, dtype=float), np.asarray(b, dtype=float))
        verts = poly.vertices
        for s in range(steps):
            if self._empty[s, pair]:
                continue
            d, o = self._dirs[s, pair], self._offs[s, pair]
            if np.any(np.max(verts @ d.T, axis=0) < o - self.tol):
                continue  # an RBPOA facet separates
            # The polytope's facets: min over the RBPOA of a . Delta, by LP on the RBPOA.
            sets = self._pair_sets[pair]
            mins = _rbpoa_support(sets.directions[s], sets.offsets[s], poly.H)
            if np.any(mins > poly.d + self.tol):
                continue
            return False
        return True

    # -- backends -----------------------------------------------------------------------------
    def intersects_box(
        self, center: ArrayLike, radius: ArrayLike, *, steps: int = 1
    ) -> NDArray[np.bool_]:
        """Whether boxes ``|Delta - center| <= radius`` meet the RBPOAs of steps ``1..steps``.

        :param center: ``(B, P, 2)`` box centres in relative position, one per pair.
        :param radius: ``(P, 2)`` (or broadcastable) half-widths.
        :return: ``(B, P)``; the exact test, conservative by ``tol``.
        """
        c = np.asarray(center, dtype=np.float64)
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), c.shape[1:])
        return self._intersects_exact(c, steps, r)

    def box_tester(self, radius: ArrayLike, *, steps: int = 1) -> BoxTester:
        """A fast ``center (B, P, 2) -> (B, P) hits`` test for boxes of fixed half-widths.

        The same test as :meth:`intersects_box`, with the thresholds for ``radius`` computed once
        (the runtime shield calls it several times per step with the same radius). A single
        ``center (P, 2)`` gives ``(P,)``; :meth:`BoxTester.clear` says whether no pair hits.
        """
        n_pairs = len(self.pairs)
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n_pairs, 2)).copy()
        threshold = np.ascontiguousarray(
            np.transpose(self._thresholds(r)[:steps], (1, 0, 2)).reshape(n_pairs, -1)
        )  # (P, steps * K)
        dirs = np.ascontiguousarray(
            np.transpose(self._dirs[:steps], (1, 3, 0, 2)).reshape(n_pairs, 2, -1)
        )  # (P, 2, steps * K)
        return BoxTester(dirs, threshold, steps)

    def _intersects_exact(
        self, center: NDArray, steps: int, radius: NDArray | None = None
    ) -> NDArray[np.bool_]:
        if radius is None:
            r, threshold = self._radius, self._facet_threshold
        else:
            r = radius
            key = r.tobytes()
            threshold = self._threshold_cache.get(key)
            if threshold is None:
                threshold = self._threshold_cache.setdefault(key, self._thresholds(r))
        # Facet k separates when the box's max of c . Delta, c . center + |c| . r, is below the
        # offset (minus tol): c . center < threshold = offset - tol - |c| . r. All steps at once:
        # (B, 1, P, 1) against (steps, P, K).
        cx, cy = center[:, None, :, 0, None], center[:, None, :, 1, None]
        separated = (cx * self._dx[:steps] + cy * self._dy[:steps] < threshold[:steps]).any(-1)
        return ~separated.all(axis=1)

    def _thresholds(self, radius: NDArray) -> NDArray[np.float64]:
        """``offset - tol - |c| . r`` per step, pair and facet, for box half-widths ``r``."""
        box = self._abs_dirs[..., 0] * radius[..., 0, None] + self._abs_dirs[..., 1] * radius[
            ..., 1, None
        ]
        return self._offs - self.tol - box

    def _intersects_highs(self, center: NDArray, steps: int) -> NDArray[np.bool_]:
        import highspy

        hits = np.zeros(center.shape[:2], dtype=bool)
        r = self._radius
        for s in range(steps):
            for p in range(len(self.pairs)):
                if self._empty[s, p]:
                    continue
                h = self._model(s, p)
                for b in range(center.shape[0]):
                    lo = center[b, p] - r[p] - self.tol
                    hi = center[b, p] + r[p] + self.tol
                    h.changeColsBounds(2, np.array([0, 1], dtype=np.int32), lo, hi)
                    h.run()
                    status = h.getModelStatus()
                    if status == highspy.HighsModelStatus.kInfeasible:
                        continue
                    if status != highspy.HighsModelStatus.kOptimal:
                        name = h.modelStatusToString(status)
                        raise RuntimeError(f"HiGHS online LP ended with {name}")
                    hits[b, p] = True
        return hits

    def _model(self, step: int, pair: int):
        key = (step, pair)
        if key not in self._highs:
            sets = self._pair_sets[pair]  # the certificate's own facets, no added axes
            self._highs[key] = _build_lp(
                np.asarray(sets.directions[step], dtype=np.float64).reshape(-1, 2),
                np.asarray(sets.offsets[step], dtype=np.float64).reshape(-1),
            )
        return self._highs[key]

    # -- helpers ------------------------------------------------------------------------------
    def _as_states(self, y: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(y, dtype=np.float64)
        n, nx = self.system.n_agents, self.system.state_dim
        if arr.shape == (n * nx,) or arr.shape == (n, nx):
            arr = arr.reshape(1, n, nx)
        elif arr.ndim == 2 and arr.shape[1] == n * nx:
            arr = arr.reshape(-1, n, nx)
        elif not (arr.ndim == 3 and arr.shape[1:] == (n, nx)):
            raise ValueError(
                f"y: expected the measured joint state ({n * nx},) or a batch (B, {n * nx}), "
                f"got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError("y: contains NaN or infinite values")
        return arr


class BoxTester:
    """Boxes of fixed half-widths against per-pair facet sets (see
    :meth:`OnlineChecker.box_tester`): ``tester(center)`` gives the hits per pair.

    :param dirs: ``(P, 2, steps * K)`` facet normals.
    :param threshold: ``(P, steps * K)``: facet ``k`` separates when ``c_k . center < threshold``.
    """

    def __init__(self, dirs: NDArray[np.float64], threshold: NDArray[np.float64], steps: int):
        self.dirs, self.threshold, self.steps = dirs, threshold, steps
        self.n_pairs = dirs.shape[0]
        self.n_facets = dirs.shape[2] // steps
        from shield.runtime.kernels import pairs_separated

        self._pairs_separated = pairs_separated

    def __call__(self, center: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``(B, P)`` hits for centres ``(B, P, 2)``, or ``(P,)`` for one ``(P, 2)`` (compiled:
        :func:`shield.runtime.kernels.pairs_separated`)."""
        if center.ndim == 2:
            separated = np.empty(self.n_pairs, dtype=bool)
            self._separated(center, separated)
            return ~separated
        dots = np.matmul(center[:, :, None, :], self.dirs)[:, :, 0]  # (B, P, steps * K)
        separated = (dots < self.threshold).reshape(center.shape[0], self.n_pairs, self.steps, -1)
        return ~separated.any(-1).all(-1)

    def clear(self, center: NDArray[np.float64]) -> bool:
        """``not self(center).any()`` for one ``center (P, 2)``: no pair's box meets its sets."""
        return self._separated(center, np.empty(self.n_pairs, dtype=bool))

    def _separated(self, center: NDArray[np.float64], out: NDArray[np.bool_]) -> bool:
        center = np.ascontiguousarray(center, dtype=np.float64)
        if center.shape != (self.n_pairs, 2):  # the compiled loop does not check its indices
            raise ValueError(f"center: expected ({self.n_pairs}, 2), got {center.shape}")
        return self._pairs_separated(
            center, self.dirs, self.threshold, self.steps, self.n_facets, out
        )


def _domain_test(system: MultiAgentSystem) -> tuple[NDArray, NDArray, NDArray[np.bool_]]:
    """Bounds on a measurement that prove the true state is in X, per agent and component.

    With noise ``eps > 0`` a measurement ``y = clip(s + e, X)`` with ``y - eps >= x_low`` and
    ``y + eps <= x_high`` implies ``s`` in ``[x_low, x_high]`` (if ``s > x_high`` then
    ``y > x_high - eps``). With ``eps = 0`` the measurement is ``clip(s)``: a value strictly inside
    proves it, one on the boundary does not, unless the component is *set by the control alone*
    (its row of ``A`` is zero, e.g. a single integrator's velocity) and every control in U puts it
    in X, so it can never leave X whatever the state was, or its domain is a single value (a
    pinned static agent, which the certificate assumes is there).
    """
    lo = system.x_low + system.eps
    hi = system.x_high - system.eps
    b_pos, b_neg = np.clip(system.B, 0, None), np.clip(system.B, None, 0)
    reach_hi = (
        np.einsum("nij,nj->ni", b_pos, system.u_high)
        + np.einsum("nij,nj->ni", b_neg, system.u_low)
        + system.c
    )
    reach_lo = (
        np.einsum("nij,nj->ni", b_pos, system.u_low)
        + np.einsum("nij,nj->ni", b_neg, system.u_high)
        + system.c
    )
    control_set = np.all(system.A == 0.0, axis=2)
    invariant = control_set & (reach_lo >= system.x_low) & (reach_hi <= system.x_high)
    # A component whose domain is one value (a pinned, static agent, measured exactly) is taken
    # at face value: the certificate assumes it sits there, and nothing else can be measured.
    pinned = (system.x_low == system.x_high) & (system.eps == 0.0)
    strict = (system.eps == 0.0) & ~invariant & ~pinned
    return lo, hi, strict


def _build_lp(directions: NDArray, offsets: NDArray):
    """A 2-column feasibility LP ``{Delta : c_k . Delta >= o_k}``; bounds set per query."""
    import highspy

    from shield.highs import new_highs

    h = new_highs(presolve="off")
    finite = np.isfinite(offsets)
    d, o = directions[finite], offsets[finite]
    inf = highspy.kHighsInf
    h.addVars(2, np.array([-inf, -inf]), np.array([inf, inf]))
    k = d.shape[0]
    if k:
        starts = np.arange(0, 2 * k, 2, dtype=np.int32)
        index = np.tile(np.array([0, 1], dtype=np.int32), k)
        h.addRows(k, o, np.full(k, inf), 2 * k, starts, index, d.reshape(-1))
    return h


def _rbpoa_support(directions: NDArray, offsets: NDArray, normals: NDArray) -> NDArray[np.float64]:
    """``min a . Delta`` over the RBPOA ``{c_k . Delta >= o_k}`` for each row ``a`` of ``normals``,
    from the polygon's vertices, lowered by ``1e-9 (1 + |value|)`` for their rounding.

    An LP's objective value would be a primal value, which can lie above the minimum by its
    optimality tolerance; a vertex enumeration of the (tens of) half-planes is exact up to
    rounding and keeps every vertex within ``1e-9`` of the facets. ``-inf`` (no separation
    claimed) when the RBPOA is unbounded, degenerate or has fewer than three finite offsets.
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    o = np.asarray(offsets, dtype=np.float64).reshape(-1)
    finite = np.isfinite(o)
    normals = np.asarray(normals, dtype=np.float64)
    try:
        poly = Polygon(-d[finite], -o[finite])
    except ValueError:
        return np.full(len(normals), -np.inf)
    mins = poly.support(normals)
    return mins - 1e-9 * (1.0 + np.abs(mins))
