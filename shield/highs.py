"""One way to make a silent HiGHS model.

highspy prints its banner when the first ``Highs`` of a process is constructed, before any option
can be set, and its thread scheduler is global to the process: the ``threads`` option must be set
once, before the first solve, and never changed afterwards (a later change makes ``run()`` fail).
:func:`new_highs` handles both: it swallows the banner at the first construction and applies the
process-wide thread count to every model it makes. Parallelise MILPs with processes, one model
each, never with threads inside one process.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Sequence
from typing import Any

import highspy
import numpy as np

__all__ = ["HIGHS_THREADS", "new_highs", "rowwise_model"]

HIGHS_THREADS = 1
"""Threads per HiGHS model; fixed for the whole process (HiGHS's scheduler is global)."""

_lock = threading.Lock()
_constructed = False


def _quiet_construct() -> highspy.Highs:
    """Construct a ``Highs`` with the process's stdout silenced (the banner is printed in C++)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    return h


def new_highs(**options: Any) -> highspy.Highs:
    """A new ``Highs`` with output off, ``threads`` at :data:`HIGHS_THREADS`, and ``options`` set.

    :param options: HiGHS option values, e.g. ``presolve="off"``, ``time_limit=10.0``.
    :raises ValueError: an option HiGHS does not accept (named).
    """
    global _constructed
    with _lock:
        if not _constructed:
            h = _quiet_construct()
            _constructed = True
        else:
            h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", HIGHS_THREADS)
    for name, value in options.items():
        status = h.setOptionValue(name, value)
        if status != highspy.HighsStatus.kOk:
            raise ValueError(f"HiGHS option {name}={value!r} was refused")
    return h


def rowwise_model(
    col_lower: Sequence[float],
    col_upper: Sequence[float],
    rows: Sequence[dict[int, float]],
    row_lower: Sequence[float],
    row_upper: Sequence[float],
    cost: Sequence[float] | None = None,
    integer: Sequence[bool] | None = None,
) -> highspy.HighsLp:
    """A HiGHS model from rows given as ``{column: coefficient}`` dicts (zeros dropped).

    :param col_lower: column bounds (``+-inf`` allowed; clipped to HiGHS's infinity).
    :param col_upper: column bounds.
    :param rows: one dict per row.
    :param row_lower: row bounds (``row_lower <= a . x <= row_upper``).
    :param row_upper: row bounds.
    :param cost: the objective (minimised; default zero).
    :param integer: per column, whether it is integer (default: all continuous).
    """
    inf = highspy.kHighsInf
    lp = highspy.HighsLp()
    n = len(col_lower)
    lp.num_col_ = n
    lp.num_row_ = len(rows)
    lp.col_cost_ = np.zeros(n) if cost is None else np.asarray(cost, dtype=np.float64)
    lp.col_lower_ = np.clip(np.asarray(col_lower, dtype=np.float64), -inf, inf)
    lp.col_upper_ = np.clip(np.asarray(col_upper, dtype=np.float64), -inf, inf)
    lp.row_lower_ = np.clip(np.asarray(row_lower, dtype=np.float64), -inf, inf)
    lp.row_upper_ = np.clip(np.asarray(row_upper, dtype=np.float64), -inf, inf)
    starts, index, value = [0], [], []
    for entries in rows:
        for col, v in sorted(entries.items()):
            if v != 0.0:
                index.append(col)
                value.append(v)
        starts.append(len(index))
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.num_col_ = n
    lp.a_matrix_.num_row_ = len(rows)
    lp.a_matrix_.start_ = np.array(starts, dtype=np.int32)
    lp.a_matrix_.index_ = np.array(index, dtype=np.int32)
    lp.a_matrix_.value_ = np.array(value, dtype=np.float64)
    if integer is not None and any(integer):
        kinds = (highspy.HighsVarType.kContinuous, highspy.HighsVarType.kInteger)
        lp.integrality_ = [kinds[bool(f)] for f in integer]
    return lp
