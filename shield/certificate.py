"""Certificates: the one contract between the offline verifier and the runtime shield.

The verifier (:mod:`shield.verify`) writes a certificate; the shield (:mod:`shield.runtime`)
reads one; neither imports the other. A certificate is a plain, versioned JSON file, typed here
once (:class:`Certificate`, :class:`PairEntry`, :class:`StepEntry`, :class:`StepProfile`,
:class:`PolicyRecord`) with ``to_dict``/``from_dict``; loading validates it and names the first
bad field. Layout (``format: "rebar-certificate"``, ``version: 1``)::

    {
      "format": "rebar-certificate", "version": 1, "created": "...",
      "system": {...MultiAgentSystem.to_dict()...}, "system_hash": "<sha256>",
      "measurement": "shared" | "independent",
      "policies": [{"agent": 0, "path": "A.npz", "sha256": "..."}, ...],
      "directions": [[cx, cy], ...],
      "options": {"steps": 1, "next_state_in_domain": false, "time_limit": null,
                  "margin": "offset = mip_dual_bound - 1e-6 * (1 + |mip_dual_bound|)", ...},
      "pairs": [{"agents": [i, j],
                 "steps": [{"directions": [...], "offsets": [...], "empty": false,
                            "status": ["optimal", ...], "verified_safe": true,
                            "profile": {...timings and node counts...}}, ...],
                 "seconds": 12.3, "verified_safe": true}, ...],
      "complete": true,
      "verified_safe": true
    }

The RBPOA of a pair at a step is ``{Δ = p_j - p_i : directions[k] . Δ >= offsets[k]}``
(:func:`polygon_from_offsets`). ``offsets[k]`` is ``null`` when there is no bound in that
direction (the set is unbounded there and the step is not verified safe), and every offset is
``null`` when ``empty`` is true (the backprojection set is empty: the pair cannot reach the target
in one step). ``verified_safe`` of the system is true only when the pair list is complete and
every pair is verified safe (its one-step RBPOA inside the collision set). Each offset is a sound
bound lowered by the certificate's ``margin`` rule (:data:`MARGIN_RULE`, :data:`CELL_MARGIN_RULE`,
:func:`offset_margin`).

**Policy paths.** A relative ``path`` is relative to the certificate's own folder: writing a
certificate (:func:`write_certificate`) rewrites relative paths for the folder it is written to,
and :func:`load_policies` resolves them against the folder it was read from, so a folder holding a
certificate and its policies can be moved as a whole. Absolute paths stay as they are.

:func:`write_certificate` writes atomically (temp file + rename), so a reader never sees half a
file; a certificate may hold some of the pairs only (``complete: false``), so that a long run can
rewrite the file as pairs finish.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.files import atomic_write
from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.errors import InputError
from shield.network import ReLUNetwork, load_network

__all__ = [
    "CELL_MARGIN_RULE",
    "FORMAT",
    "MARGIN_RULE",
    "STATUSES",
    "VERSION",
    "Certificate",
    "PairEntry",
    "PairSets",
    "PolicyRecord",
    "StepEntry",
    "StepProfile",
    "build_certificate",
    "check_policies",
    "load_certificate",
    "load_policies",
    "offset_margin",
    "open_certificate",
    "polygon_from_offsets",
    "require_system",
    "step_verified_safe",
    "strip_timings",
    "write_certificate",
]

FORMAT = "rebar-certificate"
VERSION = 1

# -- the meaning of an offset ------------------------------------------------------------------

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


# -- JSON checks -------------------------------------------------------------------------------


def _bad(message: str) -> ValueError:
    return ValueError(f"certificate: {message}")


def _need(obj: Any, key: str, where: str, types: type | tuple[type, ...]) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise _bad(f"missing field {where}{key!r}")
    value = obj[key]
    kinds = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join(t.__name__ for t in kinds)
        raise _bad(f"field {where}{key!r} should be {names}, got {type(value).__name__}")
    return value


def _finite_matrix(value: Any, where: str, cols: int) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _bad(f"field {where} is not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise _bad(f"field {where} should have shape (K, {cols}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _bad(f"field {where} contains NaN or infinite values")
    return arr


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# -- the typed entries -------------------------------------------------------------------------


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
        }
        if self.members_min is not None:
            out["members_min"] = [None if v is None else float(v) for v in self.members_min]
        return out

    @classmethod
    def from_dict(cls, data: Any, where: str = "profile") -> StepProfile:
        """Parse the JSON form (unknown keys are ignored: a profile is informational)."""
        if not isinstance(data, dict):
            raise _bad(f"field {where} should be an object")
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
                elif f.name in ("binaries", "binaries_interval", "obbt_lps"):
                    kwargs[f.name] = int(value)
                else:
                    kwargs[f.name] = float(value)
            except (TypeError, ValueError, OverflowError):
                raise _bad(f"field {where}.{f.name} has a bad value") from None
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
    """

    directions: NDArray[np.float64]
    offsets: tuple[float | None, ...]
    empty: bool
    status: tuple[str, ...]
    verified_safe: bool
    profile: StepProfile | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "directions", np.asarray(self.directions, dtype=np.float64))
        object.__setattr__(
            self, "offsets", tuple(None if o is None else float(o) for o in self.offsets)
        )
        object.__setattr__(self, "status", tuple(str(s) for s in self.status))
        object.__setattr__(self, "empty", bool(self.empty))
        object.__setattr__(self, "verified_safe", bool(self.verified_safe))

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
        return out

    @classmethod
    def from_dict(cls, step: Any, where: str, collision: Polygon) -> StepEntry:
        """Parse and validate the JSON form of a step (``where`` prefixes the field names)."""
        D = _finite_matrix(_need(step, "directions", where, list), f"{where}directions", 2)
        offsets = _need(step, "offsets", where, list)
        status = _need(step, "status", where, list)
        empty = _need(step, "empty", where, bool)
        safe = _need(step, "verified_safe", where, bool)
        if len(offsets) != len(D) or len(status) != len(D):
            raise _bad(
                f"field {where}offsets/status need {len(D)} entries (one per direction), got "
                f"{len(offsets)} and {len(status)}"
            )
        for k, o in enumerate(offsets):
            if o is None:
                continue
            if not _number(o) or not math.isfinite(o):
                raise _bad(f"field {where}offsets[{k}] should be finite or null")
            if empty:
                raise _bad(f"field {where}offsets[{k}] should be null (empty)")
        bad = [st for st in status if st not in STATUSES]
        if bad:
            raise _bad(f"field {where}status has unknown value {bad[0]!r}")
        if safe != step_verified_safe(collision, D, offsets, empty):
            raise _bad(f"field {where}verified_safe disagrees with the polygon containment")
        profile = step.get("profile")
        return cls(
            D, tuple(offsets), empty, tuple(status), safe,
            None if profile is None else StepProfile.from_dict(profile, f"{where}profile"),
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
        agents = _need(pair, "agents", where, list)
        if (
            len(agents) != 2
            or not all(isinstance(a, int) and not isinstance(a, bool) for a in agents)
            or not 0 <= agents[0] < agents[1] < system.n_agents
        ):
            raise _bad(f"field {where}agents should be [i, j], 0 <= i < j < N")
        seconds = _need(pair, "seconds", where, (int, float))
        if not math.isfinite(seconds) or seconds < 0:
            raise _bad(f"field {where}seconds should be finite and >= 0")
        safe = _need(pair, "verified_safe", where, bool)
        step_list = _need(pair, "steps", where, list)
        if not step_list:
            raise _bad(f"field {where}steps is empty")
        steps = tuple(
            StepEntry.from_dict(st, f"{where}steps[{s}].", system.collision)
            for s, st in enumerate(step_list)
        )
        if safe != steps[0].verified_safe:
            raise _bad(f"field {where}verified_safe disagrees with steps[0]")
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


# -- the certificate ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Certificate:
    """A validated certificate (built by the verifier or read from a file).

    :param system: the certified system.
    :param policies: one :class:`PolicyRecord` per agent.
    :param directions: the ``(K, 2)`` direction set of the run.
    :param options: the verification options (JSON values; ``steps``, ``margin``, ...).
    :param entries: the pairs present, in :attr:`MultiAgentSystem.pairs` order.
    :param created: ISO time of creation.
    :param base_dir: the folder relative policy paths are relative to (the file's folder once
        read; the working directory for a certificate built in memory).
    :param source: the file it was read from, if any.
    :raises ValueError: inconsistent parts (naming the field).
    """

    system: MultiAgentSystem
    policies: tuple[PolicyRecord, ...]
    directions: NDArray[np.float64]
    options: Mapping[str, Any]
    entries: tuple[PairEntry, ...]
    created: str = ""
    base_dir: Path = field(default_factory=Path.cwd)
    source: Path | None = None

    def __post_init__(self) -> None:
        system = self.system
        if len(self.policies) != system.n_agents:
            raise _bad(
                f"field 'policies' needs {system.n_agents} entries, got {len(self.policies)}"
            )
        for a, pol in enumerate(self.policies):
            sha = pol.sha256
            if not isinstance(sha, str) or len(sha) != 64 or any(
                ch not in "0123456789abcdef" for ch in sha
            ):
                raise _bad(f"field policies[{a}].sha256 is not a sha256 hex digest")
        object.__setattr__(self, "directions", _finite_matrix(self.directions, "'directions'", 2))
        object.__setattr__(self, "options", dict(self.options))
        order = {p: k for k, p in enumerate(system.pairs)}
        seen: set[tuple[int, int]] = set()
        for p, entry in enumerate(self.entries):
            if entry.agents not in order:
                raise _bad(f"field pairs[{p}].agents should be [i, j], 0 <= i < j < N")
            if entry.agents in seen:
                raise _bad(f"field pairs[{p}].agents repeats pair {list(entry.agents)}")
            seen.add(entry.agents)
        ordered = tuple(sorted(self.entries, key=lambda e: order[e.agents]))
        object.__setattr__(self, "entries", ordered)
        object.__setattr__(self, "base_dir", Path(self.base_dir))

    # -- queries --------------------------------------------------------------------------------
    @property
    def pairs(self) -> list[tuple[int, int]]:
        """The pairs the certificate covers, ``(i, j)``, in system order."""
        return [e.agents for e in self.entries]

    @property
    def complete(self) -> bool:
        """Every pair of the system is in the certificate."""
        return len(self.entries) == len(self.system.pairs)

    @property
    def verified_safe(self) -> bool:
        """The whole system is verified safe (every pair present and verified safe)."""
        return self.complete and all(e.verified_safe for e in self.entries)

    @property
    def policy_hashes(self) -> list[str]:
        """sha256 of each agent's policy."""
        return [p.sha256 for p in self.policies]

    @property
    def n_steps(self) -> int:
        """Steps per pair (the certificate's horizon)."""
        return len(self.entries[0].steps) if self.entries else 0

    def pair(self, i: int, j: int) -> PairEntry:
        """The entry of pair ``(i, j)``; ``KeyError`` if absent."""
        for e in self.entries:
            if e.agents == (i, j):
                return e
        raise KeyError(f"certificate has no pair ({i}, {j})")

    def pair_sets(self) -> list[PairSets]:
        """The RBPOAs of every pair present, as the online check reads them."""
        return [PairSets.from_entry(e) for e in self.entries]

    def with_entries(self, entries: Iterable[PairEntry]) -> Certificate:
        """The same certificate with another pair list (sorted into system order)."""
        return replace(self, entries=tuple(entries))

    # -- JSON -----------------------------------------------------------------------------------
    def to_dict(self, dest_dir: str | os.PathLike | None = None) -> dict[str, Any]:
        """The JSON form. With ``dest_dir``, relative policy paths are rewritten to be relative
        to that folder (where the file will be written)."""
        policies = []
        for p in self.policies:
            path = p.path
            if path is not None and dest_dir is not None and not os.path.isabs(path):
                path = os.path.relpath(os.path.join(self.base_dir, path), Path(dest_dir).resolve())
            policies.append(replace(p, path=path).to_dict())
        return {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "system": self.system.to_dict(),
            "system_hash": self.system.content_hash(),
            "measurement": self.system.measurement,
            "policies": policies,
            "directions": self.directions.tolist(),
            "options": json.loads(json.dumps(self.options)),
            "pairs": [e.to_dict() for e in self.entries],
            "complete": self.complete,
            "verified_safe": self.verified_safe,
        }

    @classmethod
    def from_dict(
        cls, data: Any, *, source: str | os.PathLike | None = None
    ) -> Certificate:
        """Validate a certificate's JSON form and type it.

        :param data: the parsed JSON.
        :param source: the file it was read from (its folder anchors relative policy paths).
        :raises ValueError: naming the first bad field.
        """
        if not isinstance(data, dict):
            raise _bad("the top level should be a JSON object")
        if _need(data, "format", "", str) != FORMAT:
            raise _bad(f"field 'format' should be {FORMAT!r}, got {data['format']!r}")
        if _need(data, "version", "", int) != VERSION:
            raise _bad(f"unsupported version {data['version']!r} (need {VERSION})")
        try:
            system = MultiAgentSystem.from_dict(_need(data, "system", "", dict))
        except ValueError as err:
            raise _bad(f"field 'system': {err}") from None
        if _need(data, "system_hash", "", str) != system.content_hash():
            raise _bad("field 'system_hash' does not match the 'system' description")
        if _need(data, "measurement", "", str) != system.measurement:
            raise _bad("field 'measurement' disagrees with system.measurement")
        policies = _need(data, "policies", "", list)
        if len(policies) != system.n_agents:
            raise _bad(f"field 'policies' needs {system.n_agents} entries, got {len(policies)}")
        records = []
        for a, pol in enumerate(policies):
            sha = _need(pol, "sha256", f"policies[{a}].", str)
            path = pol.get("path")
            if path is not None and not isinstance(path, str):
                raise _bad(f"field policies[{a}].path should be a string or null")
            records.append(PolicyRecord(a, path, sha))
        directions = _finite_matrix(_need(data, "directions", "", list), "'directions'", 2)
        options = _need(data, "options", "", dict)
        entries = [
            PairEntry.from_dict(pair, f"pairs[{p}].", system)
            for p, pair in enumerate(_need(data, "pairs", "", list))
        ]
        created = data.get("created", "")
        claimed = _need(data, "verified_safe", "", bool)
        base = Path(source).resolve().parent if source is not None else Path.cwd()
        cert = cls(
            system, tuple(records), directions, options, tuple(entries),
            created if isinstance(created, str) else "", base,
            None if source is None else Path(source),
        )  # fmt: skip
        if claimed and not cert.verified_safe:
            raise _bad("field 'verified_safe' is true but not every pair is present and safe")
        return cert


def build_certificate(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    policy_paths: Sequence[str | os.PathLike | None],
    directions: ArrayLike,
    pairs: Iterable[PairEntry | Any],
    *,
    steps: int = 1,
    next_state_in_domain: bool = False,
    time_limit: float | None = None,
    extra_options: Mapping[str, Any] | None = None,
) -> Certificate:
    """The certificate of (possibly some of) the pairs of ``system``.

    :param system: the verified system.
    :param networks: one policy per agent.
    :param policy_paths: where each policy was loaded from (``None`` if from memory); relative
        paths are relative to the working directory.
    :param directions: the ``(K, 2)`` direction set.
    :param pairs: finished pairs: :class:`PairEntry` or anything with an ``entry()`` method
        (:class:`shield.verify.rebar.PairResult`); fewer than all pairs = partial.
    :param steps: steps per pair.
    :param next_state_in_domain: the option used.
    :param time_limit: the per-MILP time limit used.
    :param extra_options: more options to record (gaps, OBBT, method, margin...).
    """
    if len(networks) != system.n_agents or len(policy_paths) != system.n_agents:
        raise InputError(
            "policies",
            f"need one network and one path per agent ({system.n_agents}), got "
            f"{len(networks)} networks and {len(policy_paths)} paths",
        )
    entries = [p if isinstance(p, PairEntry) else p.entry() for p in pairs]
    options: dict[str, Any] = {
        "steps": int(steps),
        "next_state_in_domain": bool(next_state_in_domain),
        "time_limit": None if time_limit is None else float(time_limit),
        "margin": MARGIN_RULE,
    }
    options.update(extra_options or {})
    return Certificate(
        system=system,
        policies=tuple(
            PolicyRecord(a, None if p is None else os.fspath(p), net.sha256())
            for a, (p, net) in enumerate(zip(policy_paths, networks, strict=True))
        ),
        directions=np.asarray(directions, dtype=np.float64),
        options=options,
        entries=tuple(entries),
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    )


def write_certificate(path: str | os.PathLike, cert: Certificate) -> Path:
    """Write ``cert`` to ``path`` atomically (temp file in the same folder, then rename), with
    relative policy paths rewritten for ``path``'s folder."""
    path = Path(path)
    data = cert.to_dict(dest_dir=path.parent)

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write, suffix=".tmp")


def load_certificate(path: str | os.PathLike) -> Certificate:
    """Read and validate a certificate file.

    :raises FileNotFoundError: no such file.
    :raises ValueError: not JSON, or not a valid certificate (the message names the file and the
        field).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"certificate file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a JSON certificate ({err})") from None
    try:
        return Certificate.from_dict(data, source=path)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def open_certificate(
    source: Certificate | str | os.PathLike,
    system: MultiAgentSystem | None = None,
    name: str | None = None,
) -> Certificate:
    """A certificate read from a file (validated) or given as one, checked against ``system``.

    :param source: a :class:`Certificate` or the path of one.
    :param system: the system it must certify (:func:`require_system`); ``None``: any.
    :param name: what ``system`` is, for the error message (e.g. ``"scenario 'rvo-pair-di'"``).
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a valid certificate, or one of another system.
    """
    cert = source if isinstance(source, Certificate) else load_certificate(source)
    if system is not None:
        require_system(cert, system, name)
    return cert


def strip_timings(cert: Certificate | Mapping[str, Any]) -> dict[str, Any]:
    """A certificate's JSON form without the fields that differ between identical runs:
    ``created``, each pair's ``seconds`` and each step's ``profile`` (timings, node counts).
    Two runs of the same verification (any backend, any worker count) give equal results."""
    data = cert.to_dict() if isinstance(cert, Certificate) else json.loads(json.dumps(cert))
    data.pop("created", None)
    for pair in data.get("pairs", []):
        pair.pop("seconds", None)
        for step in pair.get("steps", []):
            step.pop("profile", None)
    return data


def check_policies(cert: Certificate, networks: Sequence[ReLUNetwork]) -> None:
    """Refuse policies that are not the ones the certificate was computed for.

    :raises InputError: field ``policies``: wrong number of policies, or a hash mismatch (naming
        the agent and file).
    """
    if len(networks) != cert.system.n_agents:
        raise InputError(
            "policies",
            f"the certificate covers {cert.system.n_agents} agents, got {len(networks)}",
        )
    for a, (net, want) in enumerate(zip(networks, cert.policy_hashes, strict=True)):
        got = net.sha256()
        if got != want:
            raise InputError(
                "policies",
                f"agent {a} ({net.source}) has sha256 {got[:12]}..., but the certificate was "
                f"computed for {want[:12]}...; re-run `rebar verify`",
            )


def load_policies(
    cert: Certificate, relative_to: str | os.PathLike | None = None
) -> list[ReLUNetwork]:
    """The policies a certificate records, loaded and hash-checked.

    The one path rule: an absolute path is used as is; a relative one is joined to
    ``relative_to`` (default: :attr:`Certificate.base_dir`, the certificate's own folder).

    :raises InputError: field ``policies``: a policy verified from memory (no path) or whose
        hash differs.
    :raises FileNotFoundError: a recorded policy file is gone (naming the agent and the path).
    """
    base = Path(relative_to) if relative_to is not None else cert.base_dir
    nets = []
    for rec in cert.policies:
        if not rec.path:
            raise InputError(
                "policies",
                f"the policy of agent {rec.agent} has no recorded path (verified from memory); "
                "pass the backup policies explicitly",
            )
        path = Path(rec.path)
        if not path.is_absolute():
            path = base / path
        if not path.is_file():
            raise FileNotFoundError(
                f"certificate: the policy of agent {rec.agent} is missing: {rec.path} "
                f"(looked for {path})"
            )
        nets.append(load_network(path, input_dim=cert.system.joint_state_dim))
    check_policies(cert, nets)
    return nets


def require_system(cert: Certificate, system: MultiAgentSystem, name: str | None = None) -> None:
    """Refuse a certificate computed for another system than ``system``.

    :param name: what ``system`` is, for the message (e.g. ``"scenario 'rvo-pair-di'"``).
    :raises InputError: field ``certificate``, naming what differs (the measurement model or
        the rest of the description) and both hashes.
    """
    if cert.system == system:
        return
    what = (
        f"another measurement model ({cert.system.measurement!r}, not {system.measurement!r})"
        if cert.system.measurement != system.measurement
        else "a different system (dynamics, limits, domain, noise or collision set)"
    )
    where = f" {cert.source}" if cert.source is not None else ""
    this = name or "this system"
    raise InputError(
        "certificate",
        f"certificate{where} was verified for {what} than {this} (system hash "
        f"{cert.system.content_hash()[:12]} vs {system.content_hash()[:12]}, "
        f"{cert.system.n_agents} vs {system.n_agents} agents); verify the policies for {this}",
    )
