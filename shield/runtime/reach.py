"""The backup's own reach from a box of true states: an online, per-state certificate.

A pair's RBPOA (the certificate) holds over the whole domain X: it is the set of relative
positions from which *some* joint state of X and *some* measurement noise lead the backup into
collision at the next step. At a given moment the shield knows far more than a relative position:
every agent's true state lies in a small box (the exact prediction of the next state from the
current measurement's noise box), velocities included. :class:`BackupReach` asks the exact
question for that box: can any true state of the box, with any noise, under the backup, reach the
collision set at the next step? When HiGHS proves it cannot, the pair is *clear*: the backup's
next step from the box is collision-free, which is what missing the RBPOA of step 1 guarantees,
for a set the RBPOA test may refuse (the RBPOA is the same question asked of all of X at once).

The MILP (one per pair) is the verifier's pair model restricted to the box, built here from the
backup networks (``shield.runtime`` does not import the verifier): the true joint state ``s`` in
the box (which must lie in X), the measurement ``y`` with ``|y - s| <= eps`` and ``y`` in X (that
is exactly the set of ``clip(s + e, X)`` for ``s`` in X; one ``y`` for both policies under
``measurement="shared"``, one each under ``"independent"``), each policy followed by the exact clip
of its output to U (``clip(v, a, b) = a + relu(v - a) - relu(v - b)``), every ReLU encoded exactly
(big-M with one binary where its pre-activation bounds straddle 0; the bounds over the box of
``y`` are the tighter of interval arithmetic and a linear back-substitution, CROWN / DeepPoly
style, each sound on its own), the exact next positions ``A s + B u + c``, and the collision set
grown by ``TOL (1 + |d|)``. Infeasible means clear.

Soundness rests on the model being exact (no relaxation is left once the binaries are integral)
and on HiGHS's infeasibility proof, at its feasibility tolerance (1e-7), the margin ``TOL`` and a
widening of ``eps`` by ``1e-9`` covering the rounding of the env's ``s + e`` and of the
prediction: the same trust the certificate's offsets place in a MILP's dual bound. A search
stopped at :data:`MAX_NODES` nodes proves nothing, and a sampled state of the box that collides
(:meth:`BackupReach._sampled_collisions`) skips the MILP: both only ever *refuse* to certify.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import POSITION, MultiAgentSystem
from shield.network import ReLUNetwork

__all__ = ["BackupReach", "layer_bounds"]

TOL = 1e-6
"""The collision set's offsets ``d`` are grown by ``TOL (1 + |d|)`` in the MILP (the margin the
certificate's own offsets keep from a MILP's dual bound)."""
EPS_WIDEN = 1e-9
"""Added to the noise radius: the env's ``s + e`` is rounded."""

MAX_NODES = 500
"""Branch-and-bound nodes per MILP; a search stopped there proves nothing (the pair is simply
not certified by this test). A node limit keeps the answer independent of the machine's load."""
SAMPLES = 256
"""Random states tried before a pair's MILP (a colliding one refutes the pair at once)."""

Layers = list[tuple[NDArray[np.float64], NDArray[np.float64]]]


def _with_output_clip(net: ReLUNetwork, u_low: NDArray, u_high: NDArray) -> Layers:
    """The layers of ``clip(net(y), u_low, u_high)`` as a plain ReLU network (ReLU between layers,
    none after the last): ``clip(v) = a + relu(v - a) - relu(v - b)``."""
    layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64))
              for w, b in zip(net.weights, net.biases, strict=True)]  # fmt: skip
    w_last, b_last = layers[-1]
    m = w_last.shape[0]
    eye = np.eye(m)
    # v = W_last h + b_last; the two ReLU inputs v - a and v - b as one layer
    layers[-1] = (np.vstack([w_last, w_last]), np.concatenate([b_last - u_low, b_last - u_high]))
    layers.append((np.hstack([eye, -eye]), np.asarray(u_low, np.float64).copy()))
    return layers


def _relaxation(lo: NDArray, hi: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """The triangle relaxation of ``relu`` on ``[lo, hi]``: lower slope, upper slope, upper
    intercept (``alpha z <= relu(z) <= s z + t``; the lower line passes through the origin)."""
    stable_on = lo >= 0.0
    stable_off = hi <= 0.0
    unstable = ~(stable_on | stable_off)
    width = np.where(unstable, hi - lo, 1.0)
    s_up = np.where(stable_on, 1.0, np.where(unstable, hi / width, 0.0))
    t_up = np.where(unstable, -s_up * lo, 0.0)
    s_lo = np.where(stable_on, 1.0, np.where(unstable, (hi > -lo).astype(np.float64), 0.0))
    return s_lo, s_up, t_up


def _backward(
    C: NDArray, layers: Layers, relax: list[tuple[NDArray, NDArray, NDArray]], upto: int
) -> tuple[NDArray, NDArray]:
    """A lower linear bound ``C z_upto >= Lam y + beta`` of the pre-activation ``z_upto`` of layer
    ``upto``, valid wherever every earlier pre-activation lies in the bounds ``relax`` was made
    from."""
    w, b = layers[upto]
    lam = C @ w
    beta = C @ b
    for k in range(upto - 1, -1, -1):
        s_lo, s_up, t_up = relax[k]
        pos = lam >= 0.0
        beta = beta + np.where(pos, 0.0, lam * t_up).sum(axis=1)
        lam = lam * np.where(pos, s_lo, s_up)
        w, b = layers[k]
        beta = beta + lam @ b
        lam = lam @ w
    return lam, beta


def _box_min(lam: NDArray, beta: NDArray, lo: NDArray, hi: NDArray) -> NDArray:
    """``min over lo <= y <= hi`` of each row of ``lam y + beta``."""
    return beta + np.where(lam >= 0.0, lam * lo, lam * hi).sum(axis=1)


def layer_bounds(layers: Layers, lo: NDArray, hi: NDArray) -> list[tuple[NDArray, NDArray]]:
    """Pre-activation bounds ``(z_lo, z_hi)`` of every ReLU layer (all but the last) over the
    input box ``[lo, hi]``: the tighter of interval arithmetic and the linear back-substitution
    (:func:`_backward`, triangle relaxations of the earlier layers), each sound on its own."""
    relax: list[tuple[NDArray, NDArray, NDArray]] = []
    out: list[tuple[NDArray, NDArray]] = []
    h_lo, h_hi = lo, hi
    for k in range(len(layers) - 1):
        w, b = layers[k]
        w_pos, w_neg = np.maximum(w, 0.0), np.minimum(w, 0.0)
        i_lo = w_pos @ h_lo + w_neg @ h_hi + b
        i_hi = w_pos @ h_hi + w_neg @ h_lo + b
        eye = np.eye(w.shape[0])
        lam, beta = _backward(eye, layers, relax, k)
        z_lo = np.maximum(i_lo, _box_min(lam, beta, lo, hi))
        lam, beta = _backward(-eye, layers, relax, k)
        z_hi = np.minimum(i_hi, -_box_min(lam, beta, lo, hi))
        # a rounding margin: the bounds hold in real arithmetic, the encoding adds its tolerance
        pad = 1e-9 * (1.0 + np.maximum(np.abs(z_lo), np.abs(z_hi)))
        z_lo, z_hi = z_lo - pad, z_hi + pad
        out.append((z_lo, z_hi))
        relax.append(_relaxation(z_lo, z_hi))
        h_lo, h_hi = np.maximum(z_lo, 0.0), np.maximum(z_hi, 0.0)
    return out


class BackupReach:
    """Prove pairs collision-free at the next step under the backup, from a box of true joint
    states (module docstring).

    :param system: the system (dynamics, U, X, noise, collision set, measurement model).
    :param backup: the backup policies, one per agent (the certified ones).
    :param samples: random states tried first (:meth:`_sampled_collisions`; 0: none).
    :param time_limit: seconds per MILP, a guard only (the search is bounded by
        :data:`MAX_NODES`; a stopped search proves nothing).
    """

    def __init__(
        self,
        system: MultiAgentSystem,
        backup: Sequence[ReLUNetwork],
        time_limit: float = 30.0,
        samples: int = SAMPLES,
    ) -> None:
        if len(backup) != system.n_agents:
            raise ValueError(f"backup: need {system.n_agents} networks, got {len(backup)}")
        self.system = system
        self.time_limit = float(time_limit)
        self.samples = int(samples)
        self.layers = [
            _with_output_clip(net, system.u_low[k], system.u_high[k])
            for k, net in enumerate(backup)
        ]
        self.shared = system.measurement == "shared"
        self.eps = (system.eps + EPS_WIDEN).reshape(-1)
        self.pi, self.pj = (np.asarray(a) for a in system.pair_index)
        C = system.collision
        self.facets, self.offsets = np.asarray(C.H, np.float64), np.asarray(C.d, np.float64)

    def clear(
        self,
        lo: NDArray[np.float64],
        hi: NDArray[np.float64],
        pairs: NDArray[np.intp] | None = None,
    ) -> NDArray[np.bool_]:
        """Per pair, whether the backup keeps it out of the collision set at the next step from
        every true joint state of the box ``[lo, hi]`` (``(N, 4)`` each) and every noise.

        The box must lie in X (a state outside X may be measured as a clip of anything: then
        nothing is proved and every pair is ``False``).

        :param pairs: the pair indices to test (default: all); the others are ``False``.
        :return: ``(P,)`` bool.
        """
        sys_ = self.system
        out = np.zeros(len(self.pi), dtype=bool)
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if not (np.all(lo >= sys_.x_low) and np.all(hi <= sys_.x_high) and np.all(lo <= hi)):
            return out
        todo = range(len(self.pi)) if pairs is None else pairs
        s_lo, s_hi = lo.reshape(-1), hi.reshape(-1)
        x_lo, x_hi = sys_.x_low.reshape(-1), sys_.x_high.reshape(-1)
        y_lo = np.maximum(s_lo - self.eps, x_lo)
        y_hi = np.minimum(s_hi + self.eps, x_hi)
        bounds: dict[int, list[tuple[NDArray, NDArray]]] = {}
        refuted = self._sampled_collisions(lo, hi)
        for p in todo:
            if refuted[p]:  # a sampled state of the box collides: nothing to prove
                continue
            i, j = int(self.pi[p]), int(self.pj[p])
            for a in (i, j):
                if a not in bounds:
                    bounds[a] = layer_bounds(self.layers[a], y_lo, y_hi)
            out[p] = self._pair_clear(i, j, s_lo, s_hi, y_lo, y_hi, bounds)
        return out

    def _sampled_collisions(self, lo: NDArray, hi: NDArray) -> NDArray[np.bool_]:
        """Per pair, whether one of ``samples`` seeded random states of the box (its corners
        among them) and noises collides at the next step under the backup: such a pair cannot be
        proved clear, so its MILP is skipped. Only ever a reason *not* to certify."""
        sys_ = self.system
        n = self.samples
        if n < 1:
            return np.zeros(len(self.pi), dtype=bool)
        rng = np.random.default_rng(0)
        s = lo + (hi - lo) * rng.random((n, *lo.shape))
        s[: n // 4] = np.where(rng.random((n // 4, *lo.shape)) < 0.5, lo, hi)
        n_meas = 1 if self.shared else sys_.n_agents
        y = np.clip(
            s[:, None] + sys_.eps * rng.uniform(-1.0, 1.0, (n, n_meas, *lo.shape)),
            sys_.x_low, sys_.x_high,
        ).reshape(n, n_meas, -1)  # fmt: skip
        u = np.empty((n, sys_.n_agents, 2))
        for a, layers in enumerate(self.layers):
            h = y[:, min(a, n_meas - 1)]
            for k, (w, b) in enumerate(layers):
                h = h @ w.T + b
                if k < len(layers) - 1:
                    h = np.maximum(h, 0.0)
            u[:, a] = h
        return np.any(sys_.in_collision(sys_.step(s, u, clipped=True)), axis=0)

    def _pair_clear(self, i, j, s_lo, s_hi, y_lo, y_hi, bounds) -> bool:
        """The MILP of pair ``(i, j)``: is there a state of the box, a noise and the backup's
        actions with ``H (p'_j - p'_i) <= d + margin`` (the collision set, grown by the
        tolerance)? Clear when HiGHS proves there is none."""
        sys_ = self.system
        m = _Model()
        s = m.cols(s_lo, s_hi)
        n_meas = 1 if self.shared else 2
        ys = []
        for _ in range(n_meas):
            y = m.cols(y_lo, y_hi)
            for k in range(len(y)):  # -eps <= y - s <= eps
                m.row(-self.eps[k], self.eps[k], {int(y[k]): 1.0, int(s[k]): -1.0})
            ys.append(y)
        u = {}
        for slot, a in enumerate((i, j)):
            u[a] = m.network(self.layers[a], bounds[a], ys[min(slot, n_meas - 1)])
        nx = sys_.state_dim
        for h, d in zip(self.facets, self.offsets, strict=True):
            row: dict[int, float] = {}
            const = 0.0
            for a, sign in ((j, 1.0), (i, -1.0)):
                g = sign * h
                for c, v in enumerate(g @ sys_.A[a, POSITION, :]):
                    k = int(s[a * nx + c])
                    row[k] = row.get(k, 0.0) + v
                for c, v in enumerate(g @ sys_.B[a, POSITION, :]):
                    k = int(u[a][c])
                    row[k] = row.get(k, 0.0) + v
                const += float(g @ sys_.c[a, POSITION])
            m.row(-np.inf, d + TOL * (1.0 + abs(d)) - const, row)
        return m.infeasible(self.time_limit)


class _Model:
    """A small MILP assembled row by row, then solved once by HiGHS."""

    def __init__(self) -> None:
        self.lo: list[float] = []
        self.hi: list[float] = []
        self.integer: list[bool] = []
        self.rows: list[tuple[float, float, dict[int, float]]] = []

    def cols(self, lo, hi, integer: bool = False) -> NDArray[np.int64]:
        lo = np.atleast_1d(np.asarray(lo, np.float64))
        hi = np.atleast_1d(np.asarray(hi, np.float64))
        start = len(self.lo)
        self.lo += lo.tolist()
        self.hi += hi.tolist()
        self.integer += [integer] * len(lo)
        return np.arange(start, start + len(lo))

    def row(self, lo: float, hi: float, entries: dict[int, float]) -> None:
        self.rows.append((float(lo), float(hi), entries))

    def network(self, layers: Layers, bounds, x: NDArray[np.int64]) -> NDArray[np.int64]:
        """Encode ``layers`` (ReLU between, none after the last) on input columns ``x``; the
        output columns. Each ReLU with pre-activation bounds ``[l, h]``: ``h >= 0`` and ``h = z``
        when ``l >= 0``, nothing when ``h <= 0``, else the big-M hull with one binary ``d``:
        ``h >= z, h <= u d, h <= z - l (1 - d)``."""
        exprs: list[dict[int, float]] = [{int(c): 1.0} for c in x]
        last = len(layers) - 1
        for k, (w, b) in enumerate(layers):
            zs: list[dict[int, float]] = []
            for r in range(w.shape[0]):
                z: dict[int, float] = {}
                for q, e in enumerate(exprs):
                    wq = w[r, q]
                    if wq == 0.0 or not e:
                        continue
                    for col, v in e.items():
                        z[col] = z.get(col, 0.0) + wq * v
                zs.append((z, float(b[r])))
            if k == last:
                out = self.cols(np.full(len(zs), -np.inf), np.full(len(zs), np.inf))
                for (z, c), col in zip(zs, out, strict=True):
                    self.row(c, c, {**{q: -v for q, v in z.items()}, int(col): 1.0})
                return out
            z_lo, z_hi = bounds[k]
            exprs = []
            for (z, c), zl, zh in zip(zs, z_lo, z_hi, strict=True):
                zc = int(self.cols([zl], [zh])[0])
                self.row(c, c, {**{q: -v for q, v in z.items()}, zc: 1.0})  # zc = W x + b
                if zl >= 0.0:
                    exprs.append({zc: 1.0})
                elif zh <= 0.0:
                    exprs.append({})
                else:
                    hc = int(self.cols([0.0], [zh])[0])
                    dc = int(self.cols([0.0], [1.0], integer=True)[0])
                    self.row(0.0, np.inf, {hc: 1.0, zc: -1.0})  # h >= z
                    self.row(-np.inf, 0.0, {hc: 1.0, dc: -zh})  # h <= zh d
                    self.row(-np.inf, -zl, {hc: 1.0, zc: -1.0, dc: -zl})  # h <= z - zl (1 - d)
                    exprs.append({hc: 1.0})
        raise AssertionError("unreachable")

    def infeasible(self, time_limit: float) -> bool:
        """Whether HiGHS proves the model infeasible within ``time_limit`` seconds."""
        import highspy

        from shield.highs import new_highs, rowwise_model

        lp = rowwise_model(self.lo, self.hi, [r[2] for r in self.rows],
                           [r[0] for r in self.rows], [r[1] for r in self.rows],
                           integer=self.integer)  # fmt: skip
        # a node limit, not a time: the same box gets the same answer on any machine and load
        h = new_highs(time_limit=time_limit, mip_max_nodes=MAX_NODES)
        h.passModel(lp)
        h.run()
        self.n_binaries = sum(self.integer)
        return h.getModelStatus() == highspy.HighsModelStatus.kInfeasible
