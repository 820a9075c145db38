"""The options of a verification run, and the solver settings every MILP uses.

:class:`VerifyOptions` holds everything a pair's result depends on besides the system, the
policies and the directions: it is written into the certificate's ``options`` and into every
cache key, so two runs agree on a pair only if they agree on all of it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate import CELL_MARGIN_RULE, Certificate, PairEntry, build_certificate
from shield.errors import InputError
from shield.network import ReLUNetwork
from shield.verify.inputs import check_time_limit, check_whole

__all__ = [
    "AUTO_GIVE_UP",
    "AUTO_MILP_SECONDS",
    "CELLS_DEFAULT_SECONDS",
    "LEAF_MIP_OPTIONS",
    "LEAF_OBBT_BINARIES",
    "LEAF_SECONDS",
    "LEAVES_DEFAULT_SECONDS",
    "LEAVES_GAP",
    "LEAVES_GRID_SPANS",
    "HIGHS_MIP_OPTIONS",
    "METHODS",
    "MIP_ABS_GAP",
    "MIP_REL_GAP",
    "VerifyOptions",
]

MIP_REL_GAP = 1e-6
MIP_ABS_GAP = 1e-7
HIGHS_MIP_OPTIONS: dict[str, Any] = {
    "mip_heuristic_run_rins": False,
    "mip_heuristic_run_rens": False,
    "mip_allow_cut_separation_at_nodes": False,
    "mip_pool_soft_limit": 3,
    "mip_allow_restart": False,
}
"""HiGHS options of every direction's MILP, chosen by measurement (``benchmarks/bench_verify.py``
and, side by side in one run, ``benchmarks/bench_highs_options.py``).

The RINS and RENS heuristics solve sub-MIPs at the root; on the reference pairs they take about
half of the time and find nothing the shared pool of incumbents (``Highs.setSolution``) does not
already give: without them the single-integrator pair takes 36 s instead of 68 s in one process,
the double-integrator pair 27-31 s instead of 62 s, with the same offsets. Cut separation below
the root costs more than the nodes it saves on the single-integrator pair (27 s instead of 37 s
without it; the double-integrator pair is unchanged). At the root, HiGHS's separators (mostly
the path-aggregation c-MIR cuts) took about 40% of the double-integrator time without moving the
root bound; a cut pool of at most 3 cuts and no restarts (a restart repeats the root) cut the
reference pairs on 2 workers from 19.1 s to 16.5 s and from 13.4 s to 8.4 s (medians of two
interleaved repeats). None of this changes what is proved: heuristics only look for feasible
points and cuts only tighten relaxations, so the offset is still HiGHS's dual bound. Measured and
kept at their defaults: the feasibility-jump and root reduced-cost heuristics, the heuristic
effort, strong branching reliability (``mip_pscost_minreliable`` 0, 1 and 16 are slower; 2, 4
and 12 within noise), symmetry detection, presolve, the LP age limit and the dual simplex edge
weights.
"""
METHODS = ("auto", "milp", "cells", "leaves")
"""``"milp"``: exact MILPs (offsets are MIP dual bounds); ``"cells"``: the cell bound; ``"auto"``:
exact MILPs with a time limit, and where they stop there (:data:`AUTO_GIVE_UP` in a row), the
exact leaves on the step's other directions (each part giving up at its first direction that
does not close in time), then where a direction is still open the step's cell bound too, the
largest per direction; ``"leaves"``: the cell search's grid, then per
direction a best-first search whose leaves are the pair's MILP over one node
(:mod:`shield.verify.cell_exact`) (:func:`shield.verify.rebar.verify_pair`)."""
CELLS_DEFAULT_SECONDS = 60.0
"""CPU seconds of the worker per step of ``method="cells"`` when no ``time_limit`` is given (and
of the cell bound of ``method="auto"``; ``time.thread_time`` as the exact leaves count theirs)."""
LEAVES_GRID_SPANS = 1.5
"""``method="leaves"``: the side of the cell search's first grid over each agent's positions, in
units of the target box's shorter side (on ``vector-field-10``: 3 m, a grid of 7 x 7 cells of
2.86 m). A node's model bounds the policies over its position boxes cut by the target and the
MILP's cutoff (:func:`shield.verify.cell_leaves.cut_positions`), so a coarse node keeps few
binaries where it matters, and one MILP proves for a whole block of absolute positions what the
1 m grid proved cell pair by cell pair. On pair (0, 1) of ``vector-field-10``, the two
20-direction parts as workers run them: 735 node MILPs and 246.6 s in all against 2,358 and
310.9 s with cells of half the target's side (1 m), 284.1 s with 2 m; on part 20:40, cells of
3.33 m and 4 m took 183.8 s and 153.7 s against 97.9 s, their exact leaves costing seconds each
(docs/benchmarks.md)."""
LEAF_SECONDS = 10.0
"""``method="leaves"``: seconds of one node's MILP (:mod:`shield.verify.cell_exact`). On
``vector-field-10`` leaves of 1 s stop and split so often that a direction takes 2-5x longer than
with 4 s or 10 s, where almost none stops (docs/benchmarks.md)."""
LEAF_MIP_OPTIONS: dict[str, Any] = {
    **HIGHS_MIP_OPTIONS,
    "mip_heuristic_run_feasibility_jump": False,
    "mip_find_analytic_centre": False,
}
"""HiGHS options of the node MILPs of ``method="leaves"``: :data:`HIGHS_MIP_OPTIONS` without the
feasibility jump heuristic and the analytic centre (an interior-point solve at the root). Almost
every node MILP is cut off at the best member and proves that nothing of the node lies below it
(infeasible at the root), so a primal heuristic has nothing to find. On 111 node MILPs of
``vector-field-10`` pair (0, 1) (every 15th of a 20-direction part; the same statuses and dual
bounds) they take 0.89-0.90x the seconds, in two interleaved rounds. On the reference pairs'
MILPs the same two options give 0.99x and 0.98x (``bench_highs_options.py --sets
current,+nofj-noac``), within noise, so the direction MILPs keep :data:`HIGHS_MIP_OPTIONS`."""
LEAF_OBBT_BINARIES = 60
"""``method="leaves"``: a node MILP with at least this many binaries (unstable neurons of the two
policies) first has its neuron bounds tightened by LPs over its own relaxation, with the node's
cutoff and measured boxes (:meth:`shield.verify.cell_leaves.LeafLPs.node_model`). The bounds over
a node come from interval and linear bound propagation through every other agent anywhere in X;
over the states that can reach the target below the cutoff they are much looser than they need
be, and the big MILPs spend their time there: on ``vector-field-10`` pair (0, 1) a MILP of 66-73
binaries took 6.3-8.4 s and 1.5-2.8 s tightened (the 0.3 s of LPs included). The tightening costs
about 0.2-0.5 s a MILP, more than a small MILP takes (most are infeasible at the root in 0.2 s),
hence the threshold: with it a part of 20 directions took 0.71x the seconds, side by side
(docs/benchmarks.md)."""
LEAVES_DEFAULT_SECONDS = 120.0
"""CPU seconds of the worker per direction of ``method="leaves"`` (and of ``"auto"``'s exact
leaves) when no ``time_limit`` is given (:func:`shield.verify.cell_exact.close_directions`). On
pair (0, 1) of ``vector-field-10`` with the paper's policies the 40 directions close to 1e-3 in
313 core-seconds on a 2-core machine of 2026-12-24 (in an hour when the tree before the coarser
grid took 437), 8 a direction on average (docs/benchmarks.md)."""
LEAVES_GAP = 1e-3
"""How close to its witness (the best true member found) the exact leaves close a direction, and
where the cell search stops (:func:`shield.verify.cells.cell_offsets`)."""
AUTO_MILP_SECONDS = 30.0
"""``method="auto"``: seconds per MILP when no ``time_limit`` is given. The MILPs of the reference
pairs take at most 3.6 s each; those of a ``vector-field-10`` pair of the paper's [20, 20]
policies do not finish in minutes."""
AUTO_GIVE_UP = 2
"""``method="auto"``: after this many MILPs of a step in a row stop at their time limit, the step's
remaining directions get no MILP (theirs would stop there too): the exact leaves bound them, and
the cells where the leaves do not close."""


@dataclass(frozen=True)
class VerifyOptions:
    """The options of a pair verification (everything but the system, policies and directions).

    They are written into the certificate's ``options`` and into every cache key: two runs agree
    on a pair only if they agree on all of them.

    :param steps: backward steps ``tau >= 1`` per pair.
    :param next_state_in_domain: also require the next states to lie in X (released code's model).
    :param time_limit: seconds per MILP (``None``: no limit); a stopped MILP keeps a sound bound.
        Note that a time-limited result depends on the machine's speed and load.
    :param mip_rel_gap: HiGHS relative MIP gap.
    :param mip_abs_gap: HiGHS absolute MIP gap.
    :param obbt: tighten the neuron bounds by LPs before the MILPs.
    :param method: ``"auto"`` (the default: exact MILPs of at most ``time_limit`` seconds,
        default :data:`AUTO_MILP_SECONDS`; when :data:`AUTO_GIVE_UP` of them in a row stop there,
        the exact leaves and, where they do not close, the step's cell bound), ``"milp"``
        (exact, no time limit unless given), ``"cells"`` (:mod:`shield.verify.cells`;
        ``time_limit`` is then the CPU seconds per step) or ``"leaves"``
        (:mod:`shield.verify.cell_exact`; ``time_limit`` is the seconds per direction).
    """

    steps: int = 1
    next_state_in_domain: bool = False
    time_limit: float | None = None
    mip_rel_gap: float = MIP_REL_GAP
    mip_abs_gap: float = MIP_ABS_GAP
    obbt: bool = True
    method: str = "auto"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError("method", f"expected one of {METHODS}, got {self.method!r}")
        object.__setattr__(self, "steps", check_whole("steps", self.steps))
        object.__setattr__(self, "time_limit", check_time_limit(self.time_limit))
        for name in ("mip_rel_gap", "mip_abs_gap"):
            value = getattr(self, name)
            try:
                v = float(value)
            except (TypeError, ValueError):
                v = math.nan
            if not math.isfinite(v) or v < 0:
                raise InputError(name, f"must be finite and >= 0, got {value!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "next_state_in_domain", bool(self.next_state_in_domain))
        object.__setattr__(self, "obbt", bool(self.obbt))

    def verify_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`shield.verify.rebar.verify_pair` these options stand
        for."""
        return {
            "steps": self.steps,
            "next_state_in_domain": self.next_state_in_domain,
            "time_limit": self.time_limit,
            "mip_rel_gap": self.mip_rel_gap,
            "mip_abs_gap": self.mip_abs_gap,
            "obbt": self.obbt,
            "method": self.method,
        }

    def extra_options(self) -> dict[str, Any]:
        """The options :func:`shield.certificate.build_certificate` records beyond its own."""
        if self.method == "cells":  # the MILP's options play no part
            return {"method": "cells", "margin": CELL_MARGIN_RULE}
        if self.method == "leaves":  # the node MILPs use the default gaps
            return {"method": "leaves", "margin": CELL_MARGIN_RULE, "leaf_seconds": LEAF_SECONDS,
                    "leaf_obbt_binaries": LEAF_OBBT_BINARIES,
                    "leaves_seconds": f"time limit, default {LEAVES_DEFAULT_SECONDS:g}"}
        out = {"mip_rel_gap": self.mip_rel_gap, "mip_abs_gap": self.mip_abs_gap,
               "obbt": self.obbt, "method": self.method}  # fmt: skip
        if self.method == "auto":
            out.update(auto_milp_seconds=AUTO_MILP_SECONDS, auto_give_up=AUTO_GIVE_UP,
                       auto_leaves_seconds=f"{LEAVES_DEFAULT_SECONDS / AUTO_MILP_SECONDS:g} x MILP "
                       "time limit", leaf_seconds=LEAF_SECONDS,
                       leaf_obbt_binaries=LEAF_OBBT_BINARIES, leaves_gap=LEAVES_GAP,
                       auto_cells_seconds=f"min({CELLS_DEFAULT_SECONDS:g}, directions x MILP "
                       "time limit)", cells_margin=CELL_MARGIN_RULE)  # fmt: skip
        return out

    def certificate(
        self,
        system: MultiAgentSystem,
        networks: Sequence[ReLUNetwork],
        policy_paths: Sequence[str | os.PathLike | None],
        directions: NDArray[np.float64],
        pairs: Sequence[PairEntry],
    ) -> Certificate:
        """:func:`shield.certificate.build_certificate` with these options."""
        return build_certificate(
            system, networks, policy_paths, directions, pairs, steps=self.steps,
            next_state_in_domain=self.next_state_in_domain, time_limit=self.time_limit,
            extra_options=self.extra_options(),
        )  # fmt: skip
