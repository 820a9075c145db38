"""The certificate itself: the typed whole, its JSON form, and the ways it is built, written, read
and used (policy paths, system check)."""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.files import atomic_write
from rebar_env.system import MultiAgentSystem
from shield.certificate.entries import PairEntry, PairSets, PolicyRecord
from shield.certificate.rbpoa import MARGIN_RULE
from shield.certificate.schema import (
    MAX_AGENTS,
    MAX_DIRECTIONS,
    field_error,
    finite_matrix,
    need_field,
)
from shield.certificate.witness import audit_witnesses, falsify_empty
from shield.errors import InputError
from shield.network import ReLUNetwork, load_network

__all__ = [
    "FORMAT",
    "VERSION",
    "Certificate",
    "build_certificate",
    "check_policies",
    "load_certificate",
    "load_policies",
    "open_certificate",
    "require_system",
    "strip_timings",
    "write_certificate",
]

FORMAT = "rebar-certificate"
VERSION = 1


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
            raise field_error(
                f"field 'policies' needs {system.n_agents} entries, got {len(self.policies)}"
            )
        for a, pol in enumerate(self.policies):
            sha = pol.sha256
            if not isinstance(sha, str) or len(sha) != 64 or any(
                ch not in "0123456789abcdef" for ch in sha
            ):
                raise field_error(f"field policies[{a}].sha256 is not a sha256 hex digest")
        if system.n_agents > MAX_AGENTS:
            raise field_error(f"field 'system' has {system.n_agents} agents, at most {MAX_AGENTS}")
        object.__setattr__(self, "directions", finite_matrix(self.directions, "'directions'", 2))
        if len(self.directions) > MAX_DIRECTIONS:
            raise field_error(
                f"field 'directions' has {len(self.directions)} rows, at most {MAX_DIRECTIONS}"
            )
        object.__setattr__(self, "options", dict(self.options))
        order = {p: k for k, p in enumerate(system.pairs)}
        seen: set[tuple[int, int]] = set()
        for p, entry in enumerate(self.entries):
            if entry.agents not in order:
                raise field_error(f"field pairs[{p}].agents should be [i, j], 0 <= i < j < N")
            if entry.agents in seen:
                raise field_error(f"field pairs[{p}].agents repeats pair {list(entry.agents)}")
            seen.add(entry.agents)
        n_steps = self.options.get("steps")
        for p, entry in enumerate(self.entries):
            if n_steps is not None and len(entry.steps) != n_steps:
                raise field_error(
                    f"field pairs[{p}].steps has {len(entry.steps)} steps, options.steps says "
                    f"{n_steps}"
                )
            for s, step in enumerate(entry.steps):
                if not np.array_equal(step.directions, self.directions):
                    raise field_error(
                        f"field pairs[{p}].steps[{s}].directions differ from the top-level "
                        "'directions'"
                    )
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
            raise field_error("the top level should be a JSON object")
        if need_field(data, "format", "", str) != FORMAT:
            raise field_error(f"field 'format' should be {FORMAT!r}, got {data['format']!r}")
        if need_field(data, "version", "", int) != VERSION:
            raise field_error(f"unsupported version {data['version']!r} (need {VERSION})")
        try:
            system = MultiAgentSystem.from_dict(need_field(data, "system", "", dict))
        except ValueError as err:
            raise field_error(f"field 'system': {err}") from None
        if need_field(data, "system_hash", "", str) != system.content_hash():
            raise field_error("field 'system_hash' does not match the 'system' description")
        if need_field(data, "measurement", "", str) != system.measurement:
            raise field_error("field 'measurement' disagrees with system.measurement")
        policies = need_field(data, "policies", "", list)
        if len(policies) != system.n_agents:
            raise field_error(
                f"field 'policies' needs {system.n_agents} entries, got {len(policies)}"
            )
        records = []
        for a, pol in enumerate(policies):
            sha = need_field(pol, "sha256", f"policies[{a}].", str)
            if "path" not in pol:
                raise field_error(f"missing field policies[{a}].path (a string, or null)")
            path = pol["path"]
            if path is not None and not isinstance(path, str):
                raise field_error(f"field policies[{a}].path should be a string or null")
            if pol.get("agent", a) != a or isinstance(pol.get("agent"), bool):
                raise field_error(f"field policies[{a}].agent should be {a}")
            records.append(PolicyRecord(a, path, sha))
        raw_dirs = need_field(data, "directions", "", list)
        if len(raw_dirs) > MAX_DIRECTIONS:
            raise field_error(
                f"field 'directions' has {len(raw_dirs)} rows, at most {MAX_DIRECTIONS}"
            )
        directions = finite_matrix(raw_dirs, "'directions'", 2)
        options = need_field(data, "options", "", dict)
        _check_options(options)
        entries = [
            PairEntry.from_dict(pair, f"pairs[{p}].", system)
            for p, pair in enumerate(need_field(data, "pairs", "", list))
        ]
        created = data.get("created", "")
        claimed = need_field(data, "verified_safe", "", bool)
        base = Path(source).resolve().parent if source is not None else Path.cwd()
        cert = cls(
            system, tuple(records), directions, options, tuple(entries),
            created if isinstance(created, str) else "", base,
            None if source is None else Path(source),
        )  # fmt: skip
        if claimed and not cert.verified_safe:
            raise field_error(
                "field 'verified_safe' is true but not every pair is present and safe"
            )
        if need_field(data, "complete", "", bool) != cert.complete:
            raise field_error(
                f"field 'complete' is {data['complete']} but {len(cert.entries)} of the "
                f"{len(system.pairs)} pairs are present"
            )
        return cert


def _check_options(options: dict[str, Any]) -> None:
    """The options of a certificate: JSON values with no NaN or infinity anywhere, ``steps`` a
    whole number >= 1 (the steps of every pair, checked by :class:`Certificate`)."""
    steps = need_field(options, "steps", "options.", int)
    if steps < 1:
        raise field_error(f"field options.steps should be >= 1, got {steps}")

    def walk(value: Any, where: str) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            raise field_error(f"field {where} is {value} (options are finite)")
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}")
        elif isinstance(value, list):
            for k, v in enumerate(value):
                walk(v, f"{where}[{k}]")

    walk(options, "options")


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
        (:class:`shield.verify.results.PairResult`); fewer than all pairs = partial.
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
    data = read_json(path, "certificate")
    try:
        return Certificate.from_dict(data, source=path)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > 30:  # a count or an index, never 10^30
        raise ValueError(f"the integer {text[:12]}... has {len(text)} digits")
    return int(text)


def read_json(path: str | os.PathLike, what: str) -> Any:
    """The parsed JSON of a file that is not trusted: UTF-8 only, no ``NaN``/``Infinity``,
    integers of at most 30 digits, nesting that fits Python's recursion limit.

    :param path: the file.
    :param what: what it should be, for the message (``"certificate"``).
    :raises ValueError: ``"<path>: not a JSON <what> (<reason>)"``.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
        return json.loads(text, parse_constant=_no_constant, parse_int=_bounded_int)
    except UnicodeDecodeError as err:
        reason = f"not UTF-8 text at byte {err.start}"
    except json.JSONDecodeError as err:
        reason = str(err)
    except RecursionError:
        reason = "nested too deeply"
    except ValueError as err:  # _no_constant, _bounded_int
        reason = str(err)
    except IsADirectoryError:
        reason = "a directory"
    raise ValueError(f"{path}: not a JSON {what} ({reason})")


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
    Two runs of the same verification in one process (``backend="serial"``, or Ray's one pair per
    task) give equal results; on several worker processes the MILPs start from other points, so
    offsets agree to :data:`shield.verify.search.IMPLIED_TOL` and witnesses may differ."""
    data = cert.to_dict() if isinstance(cert, Certificate) else json.loads(json.dumps(cert))
    data.pop("created", None)
    for pair in data.get("pairs", []):
        pair.pop("seconds", None)
        for step in pair.get("steps", []):
            step.pop("profile", None)
    return data


def check_policies(cert: Certificate, networks: Sequence[ReLUNetwork]) -> None:
    """Refuse policies that are not the ones the certificate was computed for, then check every
    witness of the certificate with them (:func:`shield.certificate.witness.audit_witnesses`)
    and cross-check every ``empty`` step by a seeded falsification sample
    (:func:`shield.certificate.witness.falsify_empty`).

    :raises InputError: field ``policies``: wrong number of policies, or a hash mismatch (naming
        the agent and file).
    :raises ValueError: a witness that is not a member of its set, or an empty step a sample
        reaches.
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
    audit_witnesses(cert, networks)
    falsify_empty(cert, networks)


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
