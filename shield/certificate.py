"""Certificates: the plain, versioned JSON file a verification run produces.

Layout (``format: "rebar-certificate"``, ``version: 1``)::

    {
      "format": "rebar-certificate", "version": 1, "created": "...",
      "system": {...MultiAgentSystem.to_dict()...}, "system_hash": "<sha256>",
      "measurement": "shared" | "independent",
      "policies": [{"agent": 0, "path": "A.npz", "sha256": "..."}, ...],
      "directions": [[cx, cy], ...],
      "options": {"steps": 1, "next_state_in_domain": false, "time_limit": null,
                  "margin": "1e-6 * (1 + |dual bound|)", "mip_rel_gap": 1e-6, ...},
      "pairs": [{"agents": [i, j],
                 "steps": [{"directions": [...], "offsets": [...], "empty": false,
                            "status": ["optimal", ...], "verified_safe": true}, ...],
                 "seconds": 12.3, "verified_safe": true}, ...],
      "complete": true,
      "verified_safe": true
    }

The RBPOA of a pair at a step is ``{Δ = p_j - p_i : directions[k] . Δ >= offsets[k]}``.
``offsets[k]`` is ``null`` when there is no bound in that direction (the set is unbounded there
and the step is not verified safe), and every offset is ``null`` when ``empty`` is true (the
backprojection set is empty: the pair cannot reach the target in one step). ``verified_safe`` of
the system is true only when the pair list is complete and every pair is verified safe.

:func:`write_certificate` writes atomically (temp file + rename), so a reader never sees half a
file; it accepts a partial pair list (``complete: false``) so that a long run can rewrite the file
as pairs finish.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rebar_env.files import atomic_write
from rebar_env.geometry import Polygon
from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.online import CheckResult, OnlineChecker, pair_sets_from_certificate
from shield.rebar import STATUSES, PairResult, polygon_from_offsets, step_verified_safe

__all__ = [
    "FORMAT",
    "VERSION",
    "Certificate",
    "CertificatePair",
    "build_certificate",
    "check_policies",
    "load_certificate",
    "validate_certificate",
    "write_certificate",
]

FORMAT = "rebar-certificate"
VERSION = 1
MARGIN_RULE = "offset = mip_dual_bound - 1e-6 * (1 + |mip_dual_bound|)"


def build_certificate(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    policy_paths: Sequence[str | os.PathLike | None],
    directions: Any,
    pairs: Sequence[PairResult | dict],
    *,
    steps: int = 1,
    next_state_in_domain: bool = False,
    time_limit: float | None = None,
    extra_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The certificate dictionary for (possibly some of) the pairs of ``system``.

    :param system: the verified system.
    :param networks: one policy per agent.
    :param policy_paths: where each policy was loaded from (``None`` if from memory).
    :param directions: the ``(K, 2)`` direction set.
    :param pairs: finished pair results (or their dicts); fewer than all pairs = partial.
    :param steps: steps per pair.
    :param next_state_in_domain: the option used.
    :param time_limit: the per-MILP time limit used.
    :param extra_options: more options to record (gaps, OBBT...).
    """
    if len(networks) != system.n_agents or len(policy_paths) != system.n_agents:
        raise ValueError(
            f"policies: need one network and one path per agent ({system.n_agents}), got "
            f"{len(networks)} networks and {len(policy_paths)} paths"
        )
    entries = [p.to_dict() if isinstance(p, PairResult) else dict(p) for p in pairs]
    done = {tuple(e["agents"]) for e in entries}
    complete = done == set(system.pairs)
    options = {
        "steps": int(steps),
        "next_state_in_domain": bool(next_state_in_domain),
        "time_limit": None if time_limit is None else float(time_limit),
        "margin": MARGIN_RULE,
    }
    options.update(extra_options or {})
    return {
        "format": FORMAT,
        "version": VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "system": system.to_dict(),
        "system_hash": system.content_hash(),
        "measurement": system.measurement,
        "policies": [
            {"agent": a, "path": None if p is None else str(p), "sha256": net.sha256()}
            for a, (p, net) in enumerate(zip(policy_paths, networks, strict=True))
        ],
        "directions": np.asarray(directions, dtype=float).tolist(),
        "options": options,
        "pairs": entries,
        "complete": complete,
        "verified_safe": bool(complete and all(e["verified_safe"] for e in entries)),
    }


def write_certificate(path: str | os.PathLike, data: dict[str, Any]) -> Path:
    """Validate ``data`` and write it to ``path`` atomically (temp file in the same folder, rename).

    :raises ValueError: the data is not a valid certificate (nothing is written).
    """
    validate_certificate(data)

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write, suffix=".tmp")


def _need(obj: dict, key: str, where: str, types: type | tuple[type, ...]) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise ValueError(f"certificate: missing field {where}{key!r}")
    value = obj[key]
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in _tuple(types)):
        raise ValueError(
            f"certificate: field {where}{key!r} should be {_names(types)}, got "
            f"{type(value).__name__}"
        )
    return value


def _tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)


def _names(types) -> str:
    return " or ".join(t.__name__ for t in _tuple(types))


def _finite_matrix(value: Any, where: str, cols: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"certificate: field {where} is not a numeric array") from None
    if arr.ndim != 2 or (cols is not None and arr.shape[1] != cols):
        raise ValueError(
            f"certificate: field {where} should have shape (K, {cols}), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"certificate: field {where} contains NaN or infinite values")
    return arr


def validate_certificate(data: Any) -> MultiAgentSystem:
    """Check the schema, shapes and numbers of a certificate dictionary.

    :return: the certified system.
    :raises ValueError: naming the first bad field.
    """
    if not isinstance(data, dict):
        raise ValueError("certificate: the top level should be a JSON object")
    if _need(data, "format", "", str) != FORMAT:
        raise ValueError(
            f"certificate: field 'format' should be {FORMAT!r}, got {data['format']!r}"
        )
    if _need(data, "version", "", int) != VERSION:
        raise ValueError(f"certificate: unsupported version {data['version']!r} (need {VERSION})")
    try:
        system = MultiAgentSystem.from_dict(_need(data, "system", "", dict))
    except ValueError as err:
        raise ValueError(f"certificate: field 'system': {err}") from None
    if _need(data, "system_hash", "", str) != system.content_hash():
        raise ValueError("certificate: field 'system_hash' does not match the 'system' description")
    if _need(data, "measurement", "", str) != system.measurement:
        raise ValueError("certificate: field 'measurement' disagrees with system.measurement")
    policies = _need(data, "policies", "", list)
    if len(policies) != system.n_agents:
        raise ValueError(
            f"certificate: field 'policies' needs {system.n_agents} entries, got {len(policies)}"
        )
    for a, pol in enumerate(policies):
        sha = _need(pol, "sha256", f"policies[{a}].", str)
        if len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha):
            raise ValueError(f"certificate: field policies[{a}].sha256 is not a sha256 hex digest")
    _finite_matrix(_need(data, "directions", "", list), "'directions'", 2)
    _need(data, "options", "", dict)
    pairs = _need(data, "pairs", "", list)
    seen = set()
    for p, pair in enumerate(pairs):
        where = f"pairs[{p}]."
        agents = _need(pair, "agents", where, list)
        if (
            len(agents) != 2
            or not all(isinstance(a, int) and not isinstance(a, bool) for a in agents)
            or not 0 <= agents[0] < agents[1] < system.n_agents
        ):
            raise ValueError(f"certificate: field {where}agents should be [i, j], 0 <= i < j < N")
        if tuple(agents) in seen:
            raise ValueError(f"certificate: field {where}agents repeats pair {agents}")
        seen.add(tuple(agents))
        seconds = _need(pair, "seconds", where, (int, float))
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"certificate: field {where}seconds should be finite and >= 0")
        _need(pair, "verified_safe", where, bool)
        step_list = _need(pair, "steps", where, list)
        if not step_list:
            raise ValueError(f"certificate: field {where}steps is empty")
        for s, step in enumerate(step_list):
            sw = f"{where}steps[{s}]."
            D = _finite_matrix(_need(step, "directions", sw, list), f"{sw}directions", 2)
            offsets = _need(step, "offsets", sw, list)
            status = _need(step, "status", sw, list)
            empty = _need(step, "empty", sw, bool)
            safe = _need(step, "verified_safe", sw, bool)
            if len(offsets) != len(D) or len(status) != len(D):
                raise ValueError(
                    f"certificate: field {sw}offsets/status need {len(D)} entries (one per "
                    f"direction), got {len(offsets)} and {len(status)}"
                )
            for k, o in enumerate(offsets):
                if o is None:
                    continue
                if isinstance(o, bool) or not isinstance(o, (int, float)) or not math.isfinite(o):
                    raise ValueError(
                        f"certificate: field {sw}offsets[{k}] should be finite or null"
                    )
                if empty:
                    raise ValueError(f"certificate: field {sw}offsets[{k}] should be null (empty)")
            bad = [st for st in status if st not in STATUSES]
            if bad:
                raise ValueError(f"certificate: field {sw}status has unknown value {bad[0]!r}")
            if safe != step_verified_safe(system.collision, D, offsets, empty):
                raise ValueError(
                    f"certificate: field {sw}verified_safe disagrees with the polygon containment"
                )
        if pair["verified_safe"] != step_list[0]["verified_safe"]:
            raise ValueError(f"certificate: field {where}verified_safe disagrees with steps[0]")
    complete = seen == set(system.pairs)
    claimed = _need(data, "verified_safe", "", bool)
    if claimed and not (complete and all(p["verified_safe"] for p in pairs)):
        raise ValueError(
            "certificate: field 'verified_safe' is true but not every pair is present and safe"
        )
    return system


@dataclass(frozen=True)
class CertificatePair:
    """One pair of a loaded certificate.

    :param agents: ``(i, j)``.
    :param polygons: the RBPOA per step as a :class:`Polygon` (``None``: empty, unbounded or
        degenerate; see ``empty``).
    :param empty: per step, whether the backprojection set is empty.
    :param verified_safe: the pair's verdict.
    :param raw: the JSON entry.
    """

    agents: tuple[int, int]
    polygons: tuple[Polygon | None, ...]
    empty: tuple[bool, ...]
    verified_safe: bool
    raw: dict


@dataclass(frozen=True)
class Certificate:
    """A validated certificate.

    :param system: the certified system.
    :param data: the raw JSON dictionary.
    :param entries: one :class:`CertificatePair` per pair in the file.
    """

    system: MultiAgentSystem
    data: dict
    entries: tuple[CertificatePair, ...]

    @property
    def pairs(self) -> list[tuple[int, int]]:
        """The pairs the certificate covers, ``(i, j)``."""
        return [e.agents for e in self.entries]

    @property
    def verified_safe(self) -> bool:
        """The whole system is verified safe (every pair present and safe)."""
        return bool(self.data["verified_safe"])

    @property
    def complete(self) -> bool:
        """Every pair of the system is in the file."""
        return set(self.pairs) == set(self.system.pairs)

    @property
    def policy_hashes(self) -> list[str]:
        """sha256 of each agent's policy."""
        return [p["sha256"] for p in self.data["policies"]]

    def pair(self, i: int, j: int) -> CertificatePair:
        """The entry of pair ``(i, j)``; ``KeyError`` if absent."""
        for e in self.entries:
            if e.agents == (i, j):
                return e
        raise KeyError(f"certificate has no pair ({i}, {j})")

    @property
    def n_steps(self) -> int:
        """Steps per pair (the certificate's horizon)."""
        return len(self.entries[0].empty) if self.entries else 0

    def checker(self, tol: float | None = None) -> OnlineChecker:
        """The online check over this certificate's pairs (built once and cached)."""
        cached = self.__dict__.get("_checker")
        if cached is None or (tol is not None and cached.tol != tol):
            kwargs = {} if tol is None else {"tol": tol}
            cached = OnlineChecker(self.system, pair_sets_from_certificate(self), **kwargs)
            object.__setattr__(self, "_checker", cached)
        return cached

    def check(
        self,
        y: Any,
        *,
        backend: str = "exact",
        steps: int = 1,
        assume_in_domain: bool = False,
    ) -> CheckResult:
        """Online check of measured joint states against this certificate.

        :param y: the measured joint state ``(N*4,)`` or a batch ``(B, N*4)``.
        :param backend: ``"exact"`` (vectorised separating axes, default) or ``"highs"`` (LP).
        :param steps: steps ahead (``1..n_steps``).
        :param assume_in_domain: trust the true state is in X even at the domain boundary.
        :return: ``CheckResult`` with ``certified``, ``outside_domain`` and ``intersects`` arrays
            of shape ``(B, n_pairs)``, columns in :attr:`pairs` order.
        """
        return self.checker().check(
            y, steps=steps, backend=backend, assume_in_domain=assume_in_domain
        )

    @classmethod
    def from_dict(cls, data: dict) -> Certificate:
        """Validate ``data`` and wrap it."""
        system = validate_certificate(data)
        entries = []
        for pair in data["pairs"]:
            polys = tuple(
                None if st["empty"] else polygon_from_offsets(st["directions"], st["offsets"])
                for st in pair["steps"]
            )
            entries.append(
                CertificatePair(
                    agents=(pair["agents"][0], pair["agents"][1]),
                    polygons=polys,
                    empty=tuple(bool(st["empty"]) for st in pair["steps"]),
                    verified_safe=bool(pair["verified_safe"]),
                    raw=pair,
                )
            )
        return cls(system=system, data=data, entries=tuple(entries))


def load_certificate(path: str | os.PathLike) -> Certificate:
    """Read and validate a certificate file.

    :raises FileNotFoundError: no such file.
    :raises ValueError: not JSON, or not a valid certificate (the message names the field).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"certificate file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a JSON certificate ({err})") from None
    try:
        return Certificate.from_dict(data)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def check_policies(cert: Certificate, networks: Sequence[ReLUNetwork]) -> None:
    """Refuse policies that are not the ones the certificate was computed for.

    :raises ValueError: wrong number of policies, or a hash mismatch (naming the agent and file).
    """
    if len(networks) != cert.system.n_agents:
        raise ValueError(
            f"policies: the certificate covers {cert.system.n_agents} agents, got {len(networks)}"
        )
    for a, (net, want) in enumerate(zip(networks, cert.policy_hashes, strict=True)):
        got = net.sha256()
        if got != want:
            raise ValueError(
                f"policies: agent {a} ({net.source}) has sha256 {got[:12]}..., but the "
                f"certificate was computed for {want[:12]}...; re-run `rebar verify`"
            )
