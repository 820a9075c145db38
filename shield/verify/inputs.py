"""The checks of the verifier's inputs, in one place: policies, pairs, directions, limits.

Every entry point (:func:`shield.verify.rebar.verify_pair`, :func:`shield.verify.backends.
verify_pairs`, :func:`shield.verify.run.run_verification`, :class:`shield.verify.options.
VerifyOptions`) calls these, so a bad input gets the same :class:`~shield.errors.InputError`
whichever way it comes in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate.schema import MAX_AGENTS, MAX_DIRECTIONS
from shield.errors import InputError
from shield.network import ReLUNetwork

__all__ = [
    "check_directions",
    "check_networks",
    "check_pair_networks",
    "check_pairs",
    "check_time_limit",
    "check_whole",
    "parse_pairs",
]


def check_networks(system: MultiAgentSystem, networks: Sequence[ReLUNetwork]) -> None:
    """One :class:`ReLUNetwork` per agent, each mapping the joint state to a control.

    :raises InputError: field ``networks``, naming the agent and its file.
    """
    if system.n_agents > MAX_AGENTS:
        raise InputError(
            "networks", f"at most {MAX_AGENTS} agents, the system has {system.n_agents}"
        )
    if len(networks) != system.n_agents:
        raise InputError(
            "networks", f"need one policy per agent ({system.n_agents}), got {len(networks)}"
        )
    for a, net in enumerate(networks):
        if not isinstance(net, ReLUNetwork):
            raise InputError(
                "networks", f"agent {a}: expected a ReLUNetwork, got {type(net).__name__}"
            )
    check_pair_networks(system, networks, range(system.n_agents))


def check_pair_networks(
    system: MultiAgentSystem, networks: Sequence[ReLUNetwork], agents: Iterable[int]
) -> None:
    """The policies of ``agents`` take the joint state and give a control.

    :raises InputError: field ``networks``, naming the agent and its file.
    """
    for a in agents:
        net = networks[a]
        if net.input_dim != system.joint_state_dim:
            raise InputError(
                "networks",
                f"agent {a} ({net.source}): takes {net.input_dim} inputs, but the joint state of "
                f"the system's {system.n_agents} agents has {system.joint_state_dim}",
            )
        if net.output_dim != system.control_dim:
            raise InputError(
                "networks",
                f"agent {a} ({net.source}): gives {net.output_dim} outputs, the control has "
                f"{system.control_dim}",
            )


def check_directions(directions: ArrayLike) -> NDArray[np.float64]:
    """A finite ``(K, 2)`` float64 array of non-zero directions, ``3 <= K <= MAX_DIRECTIONS``
    (10,000).

    :raises InputError: field ``directions``.
    """
    try:
        D = np.asarray(directions, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("directions", "not a numeric array") from None
    if D.ndim != 2 or D.shape[1] != 2 or D.shape[0] < 3 or not np.all(np.isfinite(D)):
        raise InputError("directions", f"expected a finite (K >= 3, 2) array, got shape {D.shape}")
    if D.shape[0] > MAX_DIRECTIONS:
        raise InputError("directions", f"at most {MAX_DIRECTIONS}, got {D.shape[0]}")
    if np.any(np.linalg.norm(D, axis=1) == 0):
        raise InputError("directions", "a direction is zero")
    return D


def check_pairs(
    system: MultiAgentSystem, pairs: Iterable[tuple[int, int]] | None
) -> list[tuple[int, int]]:
    """The pairs ``(i, j)`` (default: all) as a list in :attr:`MultiAgentSystem.pairs` order.

    :raises InputError: field ``pairs``: not a pair of the system, or listed twice.
    """
    if pairs is None:
        return list(system.pairs)
    order = {p: k for k, p in enumerate(system.pairs)}
    out: list[tuple[int, int]] = []
    for p in pairs:
        pair = (int(p[0]), int(p[1]))
        if pair not in order:
            raise InputError(
                "pairs",
                f"{tuple(p)} is not a pair of the system (need 0 <= i < j < {system.n_agents})",
            )
        if pair in out:
            raise InputError("pairs", f"{pair} is listed twice")
        out.append(pair)
    return sorted(out, key=order.__getitem__)


def parse_pairs(spec: str | None, n_agents: int) -> list[tuple[int, int]]:
    """Parse a pair list such as ``"0-1,2-5"`` (``None`` or ``"all"``: every pair).

    :param spec: comma-separated ``I-J`` items, agent indices with ``I < J``.
    :param n_agents: the number of agents of the system.
    :return: the pairs in :attr:`MultiAgentSystem.pairs` order.
    :raises InputError: field ``pairs``: bad syntax, an index outside ``0..N-1``, ``I >= J`` or a
        repeated pair.
    """
    all_pairs = [(i, j) for i in range(n_agents) for j in range(i + 1, n_agents)]
    if spec is None or spec.strip().lower() == "all":
        return all_pairs
    items = [t.strip() for t in spec.split(",")]
    if not spec.strip() or any(not t for t in items):
        raise InputError("pairs", f"empty item in {spec!r}; expected e.g. '0-1,2-5'")
    seen: set[tuple[int, int]] = set()
    for item in items:
        parts = item.split("-")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise InputError(
                "pairs", f"{item!r} is not I-J (two agent indices joined by '-', e.g. '0-1')"
            )
        i, j = int(parts[0]), int(parts[1])
        for a in (i, j):
            if a >= n_agents:
                raise InputError(
                    "pairs",
                    f"agent {a} in {item!r} does not exist (the system has {n_agents} agents, "
                    f"0..{n_agents - 1})",
                )
        if i == j:
            raise InputError("pairs", f"{item!r} pairs agent {i} with itself")
        if i > j:
            raise InputError("pairs", f"write {item!r} as '{j}-{i}' (pairs are I-J with I < J)")
        if (i, j) in seen:
            raise InputError("pairs", f"pair {item!r} is listed twice")
        seen.add((i, j))
    return [p for p in all_pairs if p in seen]


def check_time_limit(time_limit: Any, name: str = "time_limit") -> float | None:
    """``None`` or positive finite seconds, as a float.

    :raises InputError: field ``name``.
    """
    if time_limit is None:
        return None
    try:
        t = float(time_limit)
    except (TypeError, ValueError):
        raise InputError(name, f"must be positive seconds, got {time_limit!r}") from None
    if not math.isfinite(t) or t <= 0:
        raise InputError(name, f"must be positive seconds, got {time_limit!r}")
    return t


def check_whole(name: str, value: Any, minimum: int = 1) -> int:
    """A whole number ``>= minimum`` (not a bool), as an int.

    :raises InputError: field ``name``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(name, f"need a whole number >= {minimum}, got {value!r}")
    if not math.isfinite(value) or int(value) != value or value < minimum:
        raise InputError(name, f"need a whole number >= {minimum}, got {value!r}")
    return int(value)
