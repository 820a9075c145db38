"""What the pair verifier returns: one step's RBPOA (:class:`StepResult`) and a pair's steps
(:class:`PairResult`), each with the certificate entry it becomes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from shield.certificate import (
    STATUS_INFEASIBLE,
    PairEntry,
    StepEntry,
    StepProfile,
    polygon_from_offsets,
)

__all__ = ["PairResult", "StepResult", "empty_step"]


@dataclass
class StepResult:
    """The RBPOA of one step as the verifier found it (step 0 = one-step backprojection of the
    collision set): the certificate's :class:`~shield.certificate.StepEntry` (:meth:`entry`) plus
    the witnesses.

    :param directions: ``(K, 2)`` directions ``c_k``.
    :param offsets: ``K`` sound offsets, ``None`` where there is no bound (or when ``empty``).
    :param empty: the backprojection set is empty (every MILP infeasible).
    :param status: per direction, one of :data:`shield.certificate.STATUSES`: ``"optimal"``,
        ``"time_limit"``, ``"infeasible"``, ``"implied"`` (no MILP: the bound implied by the
        offsets of the two neighbouring directions, within :data:`shield.verify.search.
        IMPLIED_TOL` of a feasible point) or ``"cell_bound"`` (``method="cells"``: a sound
        relaxation bound, not a MILP optimum).
    :param verified_safe: the RBPOA lies inside the collision set.
    :param profile: sizes, timings and node counts (:class:`~shield.certificate.StepProfile`).
    :param witnesses: per direction, the best true member of the set found
        (:class:`shield.certificate.Witness`: a true joint state, the measurement(s) the
        policies see, its ``c . Δ``), checked with the real policies; ``None`` if none was found.
    """

    directions: NDArray[np.float64]
    offsets: list[float | None]
    empty: bool
    status: list[str]
    verified_safe: bool
    profile: StepProfile = field(default_factory=StepProfile)
    witnesses: list[tuple[NDArray[np.float64], list[NDArray[np.float64]]] | None] = field(
        default_factory=list
    )

    @property
    def polygon(self) -> Polygon | None:
        """The RBPOA as a :class:`Polygon` (``None`` if empty, unbounded or degenerate)."""
        if self.empty:
            return None
        return polygon_from_offsets(self.directions, self.offsets)

    def entry(self) -> StepEntry:
        """The certificate's step entry (witnesses included)."""
        witnesses = tuple(self.witnesses) if len(self.witnesses) == len(self.offsets) else None
        return StepEntry(self.directions, tuple(self.offsets), self.empty, tuple(self.status),
                         self.verified_safe, self.profile, witnesses)  # fmt: skip


@dataclass
class PairResult:
    """All steps of one pair; :meth:`entry` is one entry of a certificate's ``pairs``.

    :param agents: ``(i, j)`` with ``i < j``.
    :param steps: one :class:`StepResult` per step.
    :param seconds: total wall time of the pair.
    :param verified_safe: the one-step RBPOA lies inside the collision set (Lemma 1 of the paper:
        the pair then never collides from a non-colliding start).
    """

    agents: tuple[int, int]
    steps: list[StepResult]
    seconds: float
    verified_safe: bool

    def entry(self) -> PairEntry:
        """The certificate's pair entry."""
        return PairEntry(self.agents, tuple(s.entry() for s in self.steps), self.seconds,
                         self.verified_safe)  # fmt: skip


def empty_step(D: NDArray[np.float64], **profile: Any) -> StepResult:
    """The result of a step whose backprojection set is empty (every direction infeasible)."""
    K = len(D)
    return StepResult(D.copy(), [None] * K, True, [STATUS_INFEASIBLE] * K, True,
                      StepProfile(**profile))  # fmt: skip
