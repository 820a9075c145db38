"""What a certificate's numbers mean: the RBPOA polygon of a step, the margin of every offset, the
status of every direction, and the verified-safe containment."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from rebar_env.geometry import Polygon

__all__ = [
    "CELL_MARGIN_RULE",
    "MARGIN_REL",
    "MARGIN_RULE",
    "STATUSES",
    "STATUS_CELL_BOUND",
    "STATUS_IMPLIED",
    "STATUS_INFEASIBLE",
    "STATUS_OPTIMAL",
    "STATUS_TIME_LIMIT",
    "offset_margin",
    "polygon_from_offsets",
    "step_verified_safe",
]

MARGIN_REL = 1e-6
"""The relative margin of every offset: ``offset = bound - 1e-6 (1 + |bound|)``."""
MARGIN_RULE = "offset = mip_dual_bound - 1e-6 * (1 + |mip_dual_bound|)"
"""The certificate's ``margin`` for MILP offsets (``method="milp"``)."""
CELL_MARGIN_RULE = "offset = cell_bound - 1e-6 * (1 + |cell_bound|)"
"""The certificate's ``margin`` for cell-bound offsets (``method="cells"``)."""


def offset_margin(bound: float) -> float:
    """The amount subtracted from a sound bound (a MIP dual bound, a weak-duality LP bound or a
    cell bound) before it is recorded as an offset: ``1e-6 (1 + |bound|)``.

    HiGHS accepts a point as feasible when every row is violated by at most the primal feasibility
    tolerance (1e-7, and 1e-6 for the MIP feasibility tolerance on integrality), so the LP bounds
    it proves hold for a slightly enlarged feasible set. Moving a feasible point of the true model
    by ``t`` per row changes the objective ``c . (p_j - p_i)`` (``|c| = 1``) by at most about ``t``
    times the largest coefficient norm of the rows that fix the positions (the dynamics rows have
    coefficients of order 1-10 in our models). ``1e-6 (1 + |bound|)`` covers this with a factor of
    ~10 to spare and stays three orders of magnitude below the 1e-3 the offsets are reported to.

    :param bound: the bound.
    """
    return MARGIN_REL * (1.0 + abs(bound))


STATUS_OPTIMAL = "optimal"
STATUS_TIME_LIMIT = "time_limit"
STATUS_INFEASIBLE = "infeasible"
STATUS_CELL_BOUND = "cell_bound"
STATUS_IMPLIED = "implied"
STATUSES = (STATUS_OPTIMAL, STATUS_TIME_LIMIT, STATUS_INFEASIBLE, STATUS_CELL_BOUND, STATUS_IMPLIED)
"""What bounds a direction: a MILP's optimum, a MILP stopped by its time limit (its dual bound),
an infeasible MILP (empty set), the cell search's bound, or the bound two neighbours imply."""


def polygon_from_offsets(directions: ArrayLike, offsets: Sequence[float | None]) -> Polygon | None:
    """The polygon ``{Δ : c_k . Δ >= offset_k}``, or ``None`` if it is unbounded or degenerate.

    :param directions: ``(K, 2)`` directions.
    :param offsets: ``K`` offsets; ``None`` is no constraint in that direction.
    """
    C = np.asarray(directions, dtype=np.float64)
    keep = np.array([o is not None for o in offsets], dtype=bool)
    if keep.sum() < 3:
        return None
    o = np.array([o for o in offsets if o is not None], dtype=np.float64)
    try:
        return Polygon(-C[keep], -o)
    except ValueError:
        return None


def step_verified_safe(
    collision: Polygon, directions: ArrayLike, offsets: Sequence[float | None], empty: bool
) -> bool:
    """Whether an RBPOA lies inside the collision set (exact polygon containment).

    An empty backprojection set is trivially safe; an unbounded (or degenerate) one is not.
    """
    if empty:
        return True
    poly = polygon_from_offsets(directions, offsets)
    return poly is not None and collision.contains_polygon(poly)
