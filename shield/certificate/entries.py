"""The typed parts of a certificate: one step's RBPOA, one pair, one policy record, the sets the
online check reads, and the JSON checks that name the first bad field."""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.certificate.rbpoa import (
    STATUS_INFEASIBLE,
    STATUSES,
    polygon_from_offsets,
    step_verified_safe,
)
from shield.certificate.schema import field_error, finite_matrix, is_finite_number, need_field
from shield.certificate.witness import Witness

__all__ = ["PairEntry", "PairSets", "PolicyRecord", "StepEntry", "StepProfile"]


@dataclass(frozen=True)
class StepProfile:
    """How a step was computed: sizes, timings and node counts (they differ between identical
    runs, see :func:`strip_timings`; they prove nothing).

    :param binaries: binaries of the MILP after bound tightening.
    :param binaries_interval: binaries with interval bounds only.
    :param obbt_lps: LPs of the bound tightening.
    :param seconds_build: seconds to build the model.
    :param seconds_obbt: seconds of the bound tightening (and setup).
    :param seconds_milp: seconds per direction.
    :param nodes: branch-and-bound nodes per direction (cell pairs for ``method="cells"``).
    :param seconds_wall_milp: wall time of all directions (less than their sum with workers).
    :param members_min: ``method="cells"``: per direction, the smallest ``c . Δ`` of a true
        member found (the exact minimum lies between the offset and it); ``None`` otherwise.
    :param seconds_witnesses: seconds to check (and move into the target) the witnesses.
    :param processes: how many processes solved the step's MILPs (``0``: none, or not recorded).
    :param sublevel: how many directions' MILPs were those of their sublevel set
        (:class:`shield.verify.search.DirectionSolver`; the rest were over the whole set).
    """

    binaries: int = 0
    binaries_interval: int = 0
    obbt_lps: int = 0
    seconds_build: float = 0.0
    seconds_obbt: float = 0.0
    seconds_milp: tuple[float, ...] = ()
    nodes: tuple[int, ...] = ()
    seconds_wall_milp: float = 0.0
    members_min: tuple[float | None, ...] | None = None
    seconds_witnesses: float = 0.0
    processes: int = 0
    sublevel: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``members_min`` only when present)."""
        out: dict[str, Any] = {
            "binaries": int(self.binaries),
            "binaries_interval": int(self.binaries_interval),
            "obbt_lps": int(self.obbt_lps),
            "seconds_build": float(self.seconds_build),
            "seconds_obbt": float(self.seconds_obbt),
            "seconds_milp": [float(t) for t in self.seconds_milp],
            "nodes": [int(n) for n in self.nodes],
            "seconds_wall_milp": float(self.seconds_wall_milp),
            "seconds_witnesses": float(self.seconds_witnesses),
            "processes": int(self.processes),
            "sublevel": int(self.sublevel),
        }
        if self.members_min is not None:
            out["members_min"] = [None if v is None else float(v) for v in self.members_min]
        return out

    @classmethod
    def from_dict(cls, data: Any, where: str = "profile") -> StepProfile:
        """Parse the JSON form (unknown keys are ignored: a profile is informational)."""
        if not isinstance(data, dict):
            raise field_error(f"field {where} should be an object")
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in data:
                continue
            value = data[f.name]
            try:
                if f.name in ("seconds_milp", "nodes"):
                    kind = int if f.name == "nodes" else float
                    kwargs[f.name] = tuple(kind(v) for v in value)
                elif f.name == "members_min":
                    kwargs[f.name] = (
                        None if value is None
                        else tuple(None if v is None else float(v) for v in value)
                    )  # fmt: skip
                elif f.name in ("binaries", "binaries_interval", "obbt_lps", "processes",
                                "sublevel"):
                    kwargs[f.name] = int(value)
                else:
                    kwargs[f.name] = float(value)
            except (TypeError, ValueError, OverflowError):
                raise field_error(f"field {where}.{f.name} has a bad value") from None
        return cls(**kwargs)


@dataclass(frozen=True, eq=False)
class StepEntry:
    """The RBPOA of one step of one pair (step 0: the one-step backprojection of the collision
    set; step ``k``: the backprojection of step ``k - 1``'s RBPOA).

    :param directions: ``(K, 2)`` directions ``c_k``.
    :param offsets: ``K`` sound offsets, ``None`` where there is no bound (all ``None`` when
        ``empty``).
    :param empty: the backprojection set is empty.
    :param status: per direction, one of :data:`STATUSES`.
    :param verified_safe: the RBPOA lies inside the collision set.
    :param profile: how it was computed (optional).
    :param witnesses: per direction, a true member of the set (:class:`~shield.certificate.
        witness.Witness`) or ``None``; ``None`` as a whole when the certificate records none.
        An offset above its witness's value is a contradiction (refused on load); whether each
        witness is a member is checked with the policies (:func:`shield.certificate.audit`).
    """

    directions: NDArray[np.float64]
    offsets: tuple[float | None, ...]
    empty: bool
    status: tuple[str, ...]
    verified_safe: bool
    profile: StepProfile | None = None
    witnesses: tuple[Witness | None, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "directions", np.asarray(self.directions, dtype=np.float64))
        object.__setattr__(
            self, "offsets", tuple(None if o is None else float(o) for o in self.offsets)
        )
        object.__setattr__(self, "status", tuple(str(s) for s in self.status))
        object.__setattr__(self, "empty", bool(self.empty))
        object.__setattr__(self, "verified_safe", bool(self.verified_safe))
        if self.witnesses is not None:
            object.__setattr__(self, "witnesses", tuple(self.witnesses))

    @cached_property
    def polygon(self) -> Polygon | None:
        """The RBPOA as a :class:`Polygon` (``None`` if empty, unbounded or degenerate)."""
        return None if self.empty else polygon_from_offsets(self.directions, self.offsets)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        out = {
            "directions": self.directions.tolist(),
            "offsets": list(self.offsets),
            "empty": self.empty,
            "status": list(self.status),
            "verified_safe": self.verified_safe,
        }
        if self.profile is not None:
            out["profile"] = self.profile.to_dict()
        if self.witnesses is not None:
            out["witnesses"] = [None if w is None else w.to_dict() for w in self.witnesses]
        return out

    def gaps(self) -> list[float | None]:
        """Per direction, ``witness.value - offset``: how far the offset may lie below the exact
        minimum (``None`` without an offset or a witness)."""
        ws = self.witnesses or (None,) * len(self.offsets)
        return [None if w is None or o is None else w.value - o
                for w, o in zip(ws, self.offsets, strict=True)]  # fmt: skip

    @classmethod
    def from_dict(
        cls, step: Any, where: str, collision: Polygon, system: MultiAgentSystem | None = None
    ) -> StepEntry:
        """Parse and validate the JSON form of a step (``where`` prefixes the field names)."""
        D = finite_matrix(need_field(step, "directions", where, list), f"{where}directions", 2)
        offsets = need_field(step, "offsets", where, list)
        status = need_field(step, "status", where, list)
        empty = need_field(step, "empty", where, bool)
        safe = need_field(step, "verified_safe", where, bool)
        if len(offsets) != len(D) or len(status) != len(D):
            raise field_error(
                f"field {where}offsets/status need {len(D)} entries (one per direction), got "
                f"{len(offsets)} and {len(status)}"
            )
        for k, o in enumerate(offsets):
            if o is None:
                continue
            if not is_finite_number(o):
                raise field_error(f"field {where}offsets[{k}] should be finite or null")
            if empty:
                raise field_error(f"field {where}offsets[{k}] should be null (empty)")
        bad = [st for st in status if st not in STATUSES]
        if bad:
            raise field_error(f"field {where}status has unknown value {bad[0]!r}")
        # an empty step is one whose every MILP was infeasible, and only such a step has one
        other = [st for st in status if st != STATUS_INFEASIBLE]
        if empty and other:
            raise field_error(
                f"field {where}empty is true but status has {other[0]!r} (every direction of an "
                "empty step is infeasible)"
            )
        if not empty and STATUS_INFEASIBLE in status:
            raise field_error(
                f"field {where}status has 'infeasible' but empty is false (an infeasible MILP "
                "means the set is empty)"
            )
        if safe != step_verified_safe(collision, D, offsets, empty):
            raise field_error(f"field {where}verified_safe disagrees with the polygon containment")
        profile = step.get("profile")
        witnesses = None
        raw = step.get("witnesses")
        if raw is not None:
            if not isinstance(raw, list) or len(raw) != len(D) or system is None:
                raise field_error(f"field {where}witnesses needs {len(D)} entries (or null)")
            witnesses = tuple(
                None if w is None else Witness.from_dict(w, f"{where}witnesses[{k}]", system)
                for k, w in enumerate(raw)
            )
            for k, (w, o) in enumerate(zip(witnesses, offsets, strict=True)):
                if w is None:
                    continue
                if empty:
                    raise field_error(f"field {where}witnesses[{k}]: a member of an empty set")
                if o is not None and o > w.value:
                    raise field_error(
                        f"field {where}offsets[{k}] = {o} is above its witness's value "
                        f"{w.value}: the set has a member beyond its bound"
                    )
        return cls(
            D, tuple(offsets), empty, tuple(status), safe,
            None if profile is None else StepProfile.from_dict(profile, f"{where}profile"),
            witnesses,
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class PairEntry:
    """All steps of one pair of a certificate.

    :param agents: ``(i, j)`` with ``i < j``; the relative position is ``p_j - p_i``.
    :param steps: one :class:`StepEntry` per step.
    :param seconds: wall time of the pair's verification.
    :param verified_safe: the one-step RBPOA lies inside the collision set (the paper's Lemma 1:
        the pair then never collides from a non-colliding start).
    """

    agents: tuple[int, int]
    steps: tuple[StepEntry, ...]
    seconds: float
    verified_safe: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "agents", (int(self.agents[0]), int(self.agents[1])))
        object.__setattr__(self, "steps", tuple(self.steps))
        object.__setattr__(self, "seconds", float(self.seconds))
        object.__setattr__(self, "verified_safe", bool(self.verified_safe))

    @property
    def polygons(self) -> tuple[Polygon | None, ...]:
        """The RBPOA per step (``None``: empty, unbounded or degenerate; see :attr:`empty`)."""
        return tuple(s.polygon for s in self.steps)

    @property
    def empty(self) -> tuple[bool, ...]:
        """Per step, whether the backprojection set is empty."""
        return tuple(s.empty for s in self.steps)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (one entry of a certificate's ``pairs``)."""
        return {
            "agents": list(self.agents),
            "steps": [s.to_dict() for s in self.steps],
            "seconds": self.seconds,
            "verified_safe": self.verified_safe,
        }

    @classmethod
    def from_dict(cls, pair: Any, where: str, system: MultiAgentSystem) -> PairEntry:
        """Parse and validate the JSON form of a pair (``where`` prefixes the field names)."""
        agents = need_field(pair, "agents", where, list)
        if (
            len(agents) != 2
            or not all(isinstance(a, int) and not isinstance(a, bool) for a in agents)
            or not 0 <= agents[0] < agents[1] < system.n_agents
        ):
            raise field_error(f"field {where}agents should be [i, j], 0 <= i < j < N")
        seconds = need_field(pair, "seconds", where, (int, float))
        if not is_finite_number(seconds) or seconds < 0:
            raise field_error(f"field {where}seconds should be finite and >= 0")
        safe = need_field(pair, "verified_safe", where, bool)
        step_list = need_field(pair, "steps", where, list)
        if not step_list:
            raise field_error(f"field {where}steps is empty")
        steps = tuple(
            StepEntry.from_dict(st, f"{where}steps[{s}].", system.collision, system)
            for s, st in enumerate(step_list)
        )
        if safe != steps[0].verified_safe:
            raise field_error(f"field {where}verified_safe disagrees with steps[0]")
        return cls((agents[0], agents[1]), steps, seconds, safe)


@dataclass(frozen=True)
class PolicyRecord:
    """The policy a certificate was computed for.

    :param agent: the agent index.
    :param path: where it was read from (relative to the certificate's folder, or absolute);
        ``None`` if it was verified from memory.
    :param sha256: :meth:`ReLUNetwork.sha256` of its weights.
    """

    agent: int
    path: str | None
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        return {"agent": self.agent, "path": self.path, "sha256": self.sha256}


@dataclass(frozen=True)
class PairSets:
    """The RBPOAs of one pair, one per step, as the online check reads them:
    ``directions[k] . Δ >= offsets[k]``.

    :param agents: ``(i, j)`` with ``Δ = p_j - p_i``.
    :param directions: per step, ``(K, 2)``.
    :param offsets: per step, ``(K,)``; ``-inf`` means no constraint in that direction.
    :param empty: per step, whether the backprojection set is empty (nothing can collide).
    """

    agents: tuple[int, int]
    directions: tuple[NDArray[np.float64], ...]
    offsets: tuple[NDArray[np.float64], ...]
    empty: tuple[bool, ...]

    @classmethod
    def from_entry(cls, entry: PairEntry) -> PairSets:
        """The sets of a certificate's pair entry (``null`` offsets become ``-inf``)."""
        return cls(
            agents=entry.agents,
            directions=tuple(np.asarray(st.directions, dtype=np.float64) for st in entry.steps),
            offsets=tuple(
                np.array([-np.inf if o is None else o for o in st.offsets], dtype=np.float64)
                for st in entry.steps
            ),
            empty=entry.empty,
        )
