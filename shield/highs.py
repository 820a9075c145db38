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
from typing import Any

import highspy

__all__ = ["new_highs", "HIGHS_THREADS"]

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
