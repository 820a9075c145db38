"""Witnesses: for each direction of a step, a true member of the backprojection set.

A witness of step ``k`` of pair ``(i, j)`` in direction ``c`` is a true joint state ``s`` of X
and the measurement(s) ``y`` the policies see (one for both under ``measurement="shared"``, one
for ``i`` and one for ``j`` under ``"independent"``), with ``|y - s| <= eps`` componentwise and
``y`` in X, such that the real policies of ``i`` and ``j``, fed ``float32(y)`` as the
environment feeds them, clipped to U and pushed through the exact dynamics, take the relative
position ``p_j - p_i`` into the step's target: the collision set for step 0, the RBPOA of step
``k - 1`` as the certificate records it for later steps (and both next states into X when the
certificate's ``next_state_in_domain`` option is on). Its ``value`` is ``c . (p_j - p_i)`` at
``s``.

A witness is checked, never trusted (:func:`is_member`): it proves the set is not empty and
that the exact minimum in its direction is at most ``value``, so a sound offset can never exceed
it, and ``value - offset`` bounds how far the offset lies below the exact minimum.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate.schema import field_error, finite_matrix, is_finite_number
from shield.network import ReLUNetwork

__all__ = [
    "Witness",
    "audit_witnesses",
    "falsify_empty",
    "is_member",
    "measurement_near",
    "member_refusal",
    "step_target",
    "witness_value",
]


@dataclass(frozen=True, eq=False)
class Witness:
    """A true member of a step's backprojection set (module docstring).

    :param state: the true joint state ``(N, nx)``.
    :param measurements: what the policies see: one ``(N, nx)`` array (shared) or two (the
        policy of ``i``'s, then ``j``'s).
    :param value: ``c . (p_j - p_i)`` at ``state`` for the direction it witnesses.
    """

    state: NDArray[np.float64]
    measurements: tuple[NDArray[np.float64], ...]
    value: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", np.asarray(self.state, dtype=np.float64))
        object.__setattr__(
            self, "measurements", tuple(np.asarray(y, dtype=np.float64) for y in self.measurements)
        )
        object.__setattr__(self, "value", float(self.value))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "state": self.state.tolist(),
            "measurements": [y.tolist() for y in self.measurements],
            "value": self.value,
        }

    @classmethod
    def from_dict(cls, data: Any, where: str, system: MultiAgentSystem) -> Witness:
        """Parse and check the shapes of the JSON form (``where`` names the field)."""
        if not isinstance(data, dict):
            raise field_error(f"field {where} should be an object or null")
        shape = (system.n_agents, system.state_dim)
        state = finite_matrix(data.get("state"), f"{where}.state", system.state_dim)
        ys = data.get("measurements")
        n_meas = 1 if system.measurement == "shared" else 2
        if not isinstance(ys, list) or len(ys) != n_meas:
            raise field_error(f"field {where}.measurements should hold {n_meas} measurement(s)")
        meas = tuple(
            finite_matrix(y, f"{where}.measurements[{k}]", system.state_dim)
            for k, y in enumerate(ys)
        )
        if state.shape != shape or any(y.shape != shape for y in meas):
            raise field_error(f"field {where}: state and measurements should have shape {shape}")
        value = data.get("value")
        if not is_finite_number(value):
            raise field_error(f"field {where}.value should be a finite number")
        return cls(state, meas, float(value))


def witness_value(direction: NDArray[np.float64], state: NDArray[np.float64], i: int, j: int):
    """``direction . (p_j - p_i)`` at ``state`` ``(N, nx)``."""
    return float(np.asarray(direction, dtype=np.float64) @ (state[j, :2] - state[i, :2]))


def measurement_near(
    system: MultiAgentSystem, state: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``y`` put into X and into the ``eps`` box of ``state`` (a state of X, ``(N, nx)``) as
    :func:`is_member` tests it: ``|y - state| <= eps`` computed in floating point.

    Clipping to ``[state - eps, state + eps]`` is not enough: ``state - eps`` is rounded, and
    ``y - state`` of the clipped value can exceed ``eps`` by an ulp (on ``vector-field-10``, X =
    [-10, 10] and ``eps = 0.5``: positions in (-8, -7.5), where ``state - eps`` crosses -8; the
    MILPs' minima put many measurements at that end of their box). Each component still outside
    is moved towards ``state`` one ulp at a time (a few ulps at most; ``y`` stays in X because
    ``state`` is), so the recorded measurement is within a few ulps of the clipped one and is
    what the policies are checked with.
    """
    s = np.asarray(state, dtype=np.float64)
    eps = np.broadcast_to(system.eps, s.shape)
    y = np.clip(np.clip(y, s - eps, s + eps), system.x_low, system.x_high)
    for _ in range(64):  # rounded subtraction is monotone: |y - s| shrinks with each ulp
        out = np.abs(y - s) > eps
        if not np.any(out):
            break
        y = np.where(out, np.nextafter(y, s), y)
    return y


def is_member(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    agents: tuple[int, int],
    witness: Witness,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    next_state_in_domain: bool = False,
) -> bool:
    """Whether ``witness`` is a true member of the backprojection set of ``target`` for the pair
    ``agents`` under ``networks`` (module docstring): a state of X, measurements within ``eps``
    of it and in X, and the real policies taking the pair into ``target``.

    :param system: the system.
    :param networks: one policy per agent (those of ``agents`` are run).
    :param agents: ``(i, j)``.
    :param witness: the candidate.
    :param target: ``(H, d)``: the target ``H (p'_j - p'_i) <= d`` of the next relative
        position (the collision set, or an RBPOA as half-planes; it may be unbounded).
    :param next_state_in_domain: also require both next states in X.
    """
    return member_refusal(system, networks, agents, witness, target, next_state_in_domain) is None


def member_refusal(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    agents: tuple[int, int],
    witness: Witness,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    next_state_in_domain: bool = False,
) -> str | None:
    """Why ``witness`` is not a member (:func:`is_member`, the same parameters), in words with
    the amount it misses by; ``None``: it is a member."""
    i, j = agents
    s = witness.state
    shape = (system.n_agents, system.state_dim)
    if s.shape != shape or any(y.shape != shape for y in witness.measurements):
        return f"shape: state and measurements should be {shape}"
    if not (np.all(s >= system.x_low) and np.all(s <= system.x_high)):
        return "the state is outside X"
    for y in witness.measurements:
        if not np.all(np.abs(y - s) <= system.eps):
            return f"a measurement is {np.max(np.abs(y - s) - system.eps):.3g} outside the eps box"
        if not (np.all(y >= system.x_low) and np.all(y <= system.x_high)):
            return "a measurement is outside X"
    seen = witness.measurements
    u = np.zeros((system.n_agents, system.control_dim))
    for slot, a in enumerate((i, j)):
        y = seen[min(slot, len(seen) - 1)].reshape(-1)
        u[a] = networks[a](y.astype(np.float32).astype(np.float64))  # what the env feeds
    nxt = system.step(s, u)  # clips u to U
    if next_state_in_domain and not (np.all(nxt[[i, j]] >= system.x_low[[i, j]])
                                     and np.all(nxt[[i, j]] <= system.x_high[[i, j]])):
        return "a next state is outside X"  # fmt: skip
    H, d = np.asarray(target[0]), np.asarray(target[1])
    rel = H @ (nxt[j, :2] - nxt[i, :2])
    if not np.all(rel <= d):
        return f"the next relative position is {np.max(rel - d):.3g} outside the target"
    return None


def step_target(
    collision_H: NDArray[np.float64],
    collision_d: NDArray[np.float64],
    previous: Any | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The target ``(H, d)`` of a step: the collision set for the first step, the previous step's
    RBPOA ``{c_k . Δ >= o_k}`` (its finite offsets) for the others, as the verifier used it.

    :param previous: the previous :class:`~shield.certificate.entries.StepEntry` (``None``: the
        first step).
    """
    if previous is None:
        return np.asarray(collision_H, dtype=np.float64), np.asarray(collision_d, dtype=np.float64)
    keep = [k for k, o in enumerate(previous.offsets) if o is not None]
    D = np.asarray(previous.directions, dtype=np.float64)
    return -D[keep], -np.array([previous.offsets[k] for k in keep], dtype=np.float64)


def audit_witnesses(cert: Any, networks: Sequence[ReLUNetwork]) -> None:
    """Check every witness of a certificate with the real policies (module docstring).

    :param cert: a :class:`~shield.certificate.file.Certificate`.
    :param networks: its policies (hash-checked by the caller).
    :raises ValueError: naming the pair, step and direction of a witness that is not a member.
    """
    system = cert.system
    nsid = bool(cert.options.get("next_state_in_domain", False))
    H, d = system.collision.H, system.collision.d
    for entry in cert.entries:
        previous = None
        for s, step in enumerate(entry.steps):
            target = step_target(H, d, previous)
            for k, w in enumerate(step.witnesses or ()):
                if w is not None and not is_member(system, networks, entry.agents, w, target,
                                                   nsid):  # fmt: skip
                    raise field_error(
                        f"pair {entry.agents} step {s + 1} direction {k}: the witness is not a "
                        "member of the set (a true state whose next state the policies take into "
                        "the target): the certificate does not hold for these policies"
                    )
            previous = step


def falsify_empty(
    cert: Any, networks: Sequence[ReLUNetwork], samples: int = 2048, seed: int = 0
) -> None:
    """Cross-check every ``empty`` step of a certificate by a quick seeded falsification sample.

    An empty step has no witness to check, so an ``empty: true`` written into a file would
    otherwise be trusted. For each empty step whose target is bounded (the collision set, or a
    previous step's RBPOA; a step after an empty one is empty by construction), ``samples``
    true joint states are drawn in X, three quarters of them with ``p_j - p_i`` in the target's
    bounding box grown by the pair's one-step reach, measured with the system's noise, fed as
    ``float32`` as the environment does, and stepped with
    the real policies. A sample that reaches the target is a true member of the set: it disproves
    the step. Finding none proves nothing (the step stays as sound as the verifier made it): the
    sample only catches a flipped flag. (Offsets are not sampled: a certificate built in memory
    for other policies, as tests do, need not hold for them; an offset is bounded by its
    witness.)

    :param cert: a :class:`~shield.certificate.file.Certificate`.
    :param networks: its policies (hash-checked by the caller).
    :param samples: states per empty step.
    :param seed: the seed of the sample (the same certificate gives the same verdict).
    :raises ValueError: naming the pair and step of an empty step that a sample reaches.
    """
    system = cert.system
    nsid = bool(cert.options.get("next_state_in_domain", False))
    lo, hi = system.x_low, system.x_high
    for entry in cert.entries:
        i, j = entry.agents
        previous = None
        for s, step in enumerate(entry.steps):
            if not step.empty or (previous is not None and previous.empty):
                previous = step
                continue
            target = system.collision if previous is None else previous.polygon
            previous = step
            if target is None:  # an unbounded previous RBPOA: no box to sample near
                continue
            rng = np.random.default_rng([seed, i, j, s])
            x = rng.uniform(lo, hi, size=(samples, system.n_agents, system.state_dim))
            reach = _reach(system, i) + _reach(system, j)
            v = target.vertices
            near = (3 * samples) // 4
            delta = rng.uniform(v.min(axis=0) - reach, v.max(axis=0) + reach, size=(near, 2))
            x[:near, j, :2] = np.clip(x[:near, i, :2] + delta, lo[j, :2], hi[j, :2])
            shared = system.measurement == "shared"
            ys = [system.measure(x, rng)] * 2 if shared else [system.measure(x, rng) for _ in "ij"]
            u = np.zeros((samples, system.n_agents, system.control_dim))
            for y, a in zip(ys, (i, j), strict=True):
                flat = y.reshape(samples, -1).astype(np.float32).astype(np.float64)
                u[:, a] = networks[a](flat)
            nxt = system.step(x, u)
            hit = target.contains(nxt[:, j, :2] - nxt[:, i, :2])
            if nsid:
                hit &= np.all((nxt[:, [i, j]] >= lo[[i, j]]) & (nxt[:, [i, j]] <= hi[[i, j]]),
                              axis=(1, 2))  # fmt: skip
            where = f"pair {entry.agents} step {s + 1}"
            if np.any(hit):
                raise field_error(
                    f"{where} is marked empty, but a sampled state (sample "
                    f"{int(np.argmax(hit))} of {samples}, seed {seed}) reaches its target with "
                    "these policies: the certificate does not hold"
                )


def _reach(system: MultiAgentSystem, agent: int) -> NDArray[np.float64]:
    """A bound on ``|p' - p|`` per axis of ``agent`` over X and U (interval arithmetic)."""
    M = np.hstack([system.A[agent] - np.eye(system.state_dim), system.B[agent]])[:2]
    lo = np.concatenate([system.x_low[agent], system.u_low[agent]])
    hi = np.concatenate([system.x_high[agent], system.u_high[agent]])
    top = np.maximum(M, 0) @ hi + np.minimum(M, 0) @ lo + system.c[agent][:2]
    bot = np.maximum(M, 0) @ lo + np.minimum(M, 0) @ hi + system.c[agent][:2]
    return np.maximum(np.abs(top), np.abs(bot))
