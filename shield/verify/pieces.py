"""The linear pieces of a pair model, and a local search over them for good members of the set.

Fixing every binary of a :class:`~shield.verify.milp.PairModel` (every hidden neuron's phase and
every control's clip) leaves an LP: the best point of one *linear piece* of the two policies for a
direction ``c``. :class:`PieceSearch` solves such LPs and walks from piece to piece: from a
point, to the best point of its piece, then across a neuron that sits on its threshold to the
neighbouring piece while that improves ``c . (p_j - p_i)``.

It only ever finds feasible points, never bounds: :mod:`shield.verify.search` uses it for the MILPs'
starting points, :mod:`shield.verify.cells` for members of the set, which bound each exact minimum
from above (there every point is checked again with the real policies before it counts).
"""

from __future__ import annotations

from collections.abc import Sequence

import highspy
import numpy as np
from numpy.typing import NDArray

from shield.highs import new_highs
from shield.verify.milp import PairModel

__all__ = ["PieceSearch", "POLISH_MOVES"]

POLISH_MOVES = 30
"""At most this many moves to a neighbouring piece per :meth:`PieceSearch.polish`."""

_ON_THRESHOLD = 1e-6


class PieceSearch:
    """The LP of one linear piece of ``model`` (one ``Highs``, built once; each query changes
    only the binaries' bounds and the costs).

    :param model: the pair model (its integrality is dropped here).
    :param target_margin: solve with the target rows ``H Δ' <= d - target_margin`` (and, when
        the model requires the next states in X, those that far inside X), so that the points
        found stay inside the target when the real policies are evaluated at them (the LP meets
        its rows only to its feasibility tolerance); ``0``: the model's own rows, whose points
        are feasible starts for the model's MILP.
    :param domain_margin: how far inside X the next states are kept when the model requires
        them in X (``None``: ``target_margin``). ``0`` where a margin would empty the piece: a
        single integrator's next velocity is its control, which a saturated piece fixes at the
        bound of U, equal to X's.
    :param true_noise: solve with each measurement in the true ``eps`` box of the state and in
        X, not in the model's box (wider by the float32 slack of the observations, which the
        MILPs' minima use): its points are then members up to the LP's tolerances and the
        float32 rounding of the policy input, with no move into the box that would change the
        policies' output and eat the target margin (on ``vector-field-10``, moving the points
        of the model's box took up to 9e-6 of the 1e-5 margin).
    """

    def __init__(
        self,
        model: PairModel,
        target_margin: float = 0.0,
        true_noise: bool = False,
        domain_margin: float | None = None,
    ) -> None:
        if target_margin < 0:
            raise ValueError(f"target_margin: must be >= 0, got {target_margin!r}")
        domain_margin = target_margin if domain_margin is None else float(domain_margin)
        if not domain_margin >= 0:
            raise ValueError(f"domain_margin: must be >= 0, got {domain_margin!r}")
        self.model = model
        self.pre, self.threshold, self.binary = model.switches()
        self._binary32 = self.binary.astype(np.int32)
        self._cols = model.objective_columns().astype(np.int32)
        lp = model.to_highs_lp()
        lp.integrality_ = []
        self.h = new_highs()
        self.h.passModel(lp)
        rows = model.target_rows.astype(np.int32)
        if target_margin and len(rows):
            a = model.arrays
            self.h.changeRowsBounds(len(rows), rows, a["row_lo"][rows],
                                    a["row_hi"][rows] - target_margin)  # fmt: skip
        if domain_margin and model.next_state_in_domain:
            # a minimum often steps a state onto a side of X (a velocity at its limit): without
            # the margin, the float32 input of the real policies puts it just outside
            a, system = model.arrays, model.system
            for agent in (model.i, model.j):
                cols = model.next[agent]
                lo = np.maximum(a["col_lo"][cols], system.x_low[agent] + domain_margin)
                hi = np.minimum(a["col_hi"][cols], system.x_high[agent] - domain_margin)
                keep = lo <= hi  # a side narrower than the margin keeps its bounds
                self.h.changeColsBounds(len(cols), cols.astype(np.int32),
                                        np.where(keep, lo, a["col_lo"][cols]),
                                        np.where(keep, hi, a["col_hi"][cols]))  # fmt: skip
        if true_noise:
            system = model.system
            eps = np.broadcast_to(system.eps, system.x_low.shape).reshape(-1)
            x_lo, x_hi = system.x_low.reshape(-1), system.x_high.reshape(-1)
            a = model.arrays
            for noise, y in zip(model.noise_rows, model.y, strict=True):
                self.h.changeRowsBounds(len(noise), noise.astype(np.int32), -eps, eps)
                lo = np.maximum(a["col_lo"][y], x_lo)
                hi = np.minimum(a["col_hi"][y], x_hi)
                self.h.changeColsBounds(len(y), y.astype(np.int32), lo, hi)

    def pattern(self, seen: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        """The binaries' values (0/1) of the piece that contains the measurements ``seen``
        (what the policies of ``i`` and ``j`` see, ``(joint_state_dim,)`` each)."""
        model = self.model
        value_of: dict[int, float] = {}  # column -> its value at the measurement
        for slot, agent in enumerate((model.i, model.j)):
            cols = model.nets[agent]
            layers = model.networks[agent].pre_activations(seen[slot])
            for z_cols, z in zip([*cols.z, cols.v], layers, strict=True):
                value_of.update(zip(z_cols.tolist(), z.tolist(), strict=True))
        return np.array([value_of[int(col)] >= t
                         for col, t in zip(self.pre, self.threshold, strict=True)],
                        dtype=np.float64)  # fmt: skip

    def solve(
        self, pattern: NDArray[np.float64], c: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64] | None]:
        """Minimise ``c . (p_j - p_i)`` over the linear piece of the binaries ``pattern``.

        :return: the value and the point (all columns), or ``(inf, None)``: the piece is empty.
        """
        h, cost = self.h, self.model.direction_cost(c)
        h.changeColsBounds(len(self._binary32), self._binary32, pattern, pattern)
        h.changeColsCost(len(self._cols), self._cols, cost)
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return np.inf, None
        x = np.asarray(h.getSolution().col_value, dtype=np.float64)
        x[self.binary] = pattern
        return float(cost @ x[self._cols]), x

    def polish(
        self,
        pattern: NDArray[np.float64],
        c: NDArray[np.float64],
        max_moves: int = POLISH_MOVES,
    ) -> tuple[float, NDArray[np.float64] | None]:
        """The best point of ``pattern``'s piece, then, while it improves, the best point of a
        neighbouring piece (one binary flipped whose value sits on its threshold).

        :return: the value and the point, or ``(inf, None)`` when the first piece is empty.
        """
        best, point = self.solve(pattern, c)
        for _ in range(max_moves if point is not None else 0):
            on_edge = np.nonzero(np.abs(point[self.pre] - self.threshold) <= _ON_THRESHOLD)[0]
            for n in on_edge:
                flipped = pattern.copy()
                flipped[n] = 1.0 - flipped[n]
                value, other = self.solve(flipped, c)
                if value < best - 1e-9:
                    best, point, pattern = value, other, flipped
                    break
            else:
                break
        return best, point
