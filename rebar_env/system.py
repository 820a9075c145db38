"""The system description: dynamics, limits, domain, noise and collision set of N agents.

One :class:`MultiAgentSystem` is used by the environment (to step), by the verifier (to encode the
MILP) and by the shield (to check online), and it is written into every certificate, so the three
can never disagree. Every agent has the state ``[x, y, vx, vy]`` (positions first) and obeys

    x' = A_i x + B_i u + c_i,       u in U_i = [u_low_i, u_high_i]  (box),

with true states in the box domain ``X_i = [x_low_i, x_high_i]`` and measurements
``y = clip(x + e, X)`` with ``|e| <= eps_i`` componentwise. Two agents ``i < j`` collide when their
relative position ``p_j - p_i`` lies in the collision polygon ``H (p_j - p_i) <= d``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.geometry import Polygon

__all__ = [
    "LinearDynamics",
    "MultiAgentSystem",
    "double_integrator",
    "single_integrator",
    "MEASUREMENT_MODELS",
]

STATE_DIM = 4
CONTROL_DIM = 2
POSITION = slice(0, 2)
MEASUREMENT_MODELS = ("shared", "independent")
Measurement = Literal["shared", "independent"]


def _array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    try:
        arr = np.broadcast_to(arr, shape).copy()
    except ValueError:
        raise ValueError(
            f"{name}: expected shape {shape} (or broadcastable), got {arr.shape}"
        ) from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


@dataclass(frozen=True, eq=False)
class LinearDynamics:
    """One agent's ``x' = A x + B u + c`` with state ``[x, y, vx, vy]`` and control ``[ux, uy]``."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    c: NDArray[np.float64] = field(default_factory=lambda: np.zeros(STATE_DIM))
    name: str = "linear"

    def __post_init__(self) -> None:
        object.__setattr__(self, "A", _array("A", self.A, (STATE_DIM, STATE_DIM)))
        object.__setattr__(self, "B", _array("B", self.B, (STATE_DIM, CONTROL_DIM)))
        object.__setattr__(self, "c", _array("c", self.c, (STATE_DIM,)))


def double_integrator(dt: float = 1.0) -> LinearDynamics:
    """``p' = p + dt v + dt^2/2 u``, ``v' = v + dt u`` (``dt = 1``: the paper's released setup)."""
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt: must be positive and finite, got {dt!r}")
    eye = np.eye(2)
    A = np.block([[eye, dt * eye], [np.zeros((2, 2)), eye]])
    B = np.vstack([0.5 * dt**2 * eye, dt * eye])
    return LinearDynamics(A, B, np.zeros(STATE_DIM), name=f"double_integrator(dt={dt:g})")


def single_integrator() -> LinearDynamics:
    """``p' = p + u``, ``v' = u``: the velocity component records the last control."""
    eye = np.eye(2)
    A = np.block([[eye, np.zeros((2, 2))], [np.zeros((2, 2)), np.zeros((2, 2))]])
    B = np.vstack([eye, eye])
    return LinearDynamics(A, B, np.zeros(STATE_DIM), name="single_integrator")


@dataclass(frozen=True, eq=False)
class MultiAgentSystem:
    """N agents with linear dynamics, box controls, a box domain, L-inf noise and a collision set.

    Arrays are stacked over agents: ``A`` is ``(N, 4, 4)``, ``B`` ``(N, 4, 2)``, ``c``, ``x_low``,
    ``x_high`` and ``eps`` ``(N, 4)``, ``u_low`` and ``u_high`` ``(N, 2)``.

    :param A: state matrices.
    :param B: input matrices.
    :param c: constant (exogenous) terms.
    :param u_low: lower control limits.
    :param u_high: upper control limits.
    :param x_low: lower corner of the state domain X.
    :param x_high: upper corner of the state domain X.
    :param eps: measurement-noise radius per state component (``|y - x| <= eps``).
    :param collision: the collision polygon in relative position ``p_j - p_i``.
    :param measurement: ``"shared"`` (one measurement of the joint state feeds every policy, the
        paper's model) or ``"independent"`` (each agent gets its own draw).
    :param dynamics_names: human-readable name of each agent's dynamics.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    c: NDArray[np.float64]
    u_low: NDArray[np.float64]
    u_high: NDArray[np.float64]
    x_low: NDArray[np.float64]
    x_high: NDArray[np.float64]
    eps: NDArray[np.float64]
    collision: Polygon
    measurement: Measurement = "shared"
    dynamics_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=np.float64)
        if A.ndim != 3 or A.shape[0] < 2:
            raise ValueError(f"A: expected shape (N, 4, 4) with N >= 2 agents, got {A.shape}")
        n = A.shape[0]
        for name, shape in (
            ("A", (n, STATE_DIM, STATE_DIM)),
            ("B", (n, STATE_DIM, CONTROL_DIM)),
            ("c", (n, STATE_DIM)),
            ("u_low", (n, CONTROL_DIM)),
            ("u_high", (n, CONTROL_DIM)),
            ("x_low", (n, STATE_DIM)),
            ("x_high", (n, STATE_DIM)),
            ("eps", (n, STATE_DIM)),
        ):
            object.__setattr__(self, name, _array(name, getattr(self, name), shape))
        for lo, hi in (("u_low", "u_high"), ("x_low", "x_high")):
            bad = np.argwhere(getattr(self, lo) > getattr(self, hi))
            if bad.size:
                agent, comp = bad[0]
                raise ValueError(
                    f"{lo}/{hi}: empty interval for agent {agent}, component {comp} "
                    f"({getattr(self, lo)[agent, comp]} > {getattr(self, hi)[agent, comp]})"
                )
        if np.any(self.eps < 0):
            agent, comp = np.argwhere(self.eps < 0)[0]
            raise ValueError(f"eps: negative noise radius for agent {agent}, component {comp}")
        if not isinstance(self.collision, Polygon):
            raise ValueError(f"collision: expected a Polygon, got {type(self.collision).__name__}")
        if self.measurement not in MEASUREMENT_MODELS:
            raise ValueError(
                f"measurement: expected one of {MEASUREMENT_MODELS}, got {self.measurement!r}"
            )
        names = tuple(self.dynamics_names) or ("linear",) * n
        if len(names) != n:
            raise ValueError(f"dynamics_names: expected {n} names, got {len(names)}")
        object.__setattr__(self, "dynamics_names", names)
        # step's matrices: A^T (N, 4, 4), B^T (N, 2, 4) and c (N, 4), float64
        transposed = (np.swapaxes(self.A, -1, -2).astype(np.float64),
                      np.swapaxes(self.B, -1, -2).astype(np.float64),
                      np.asarray(self.c, dtype=np.float64))  # fmt: skip
        matrices = tuple(np.ascontiguousarray(m) for m in transposed)
        object.__setattr__(self, "_step_matrices", matrices)
        object.__setattr__(self, "_pair_index", np.triu_indices(n, k=1))

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def homogeneous(
        cls,
        n_agents: int,
        dynamics: LinearDynamics,
        *,
        u_max: float | ArrayLike,
        position_low: ArrayLike,
        position_high: ArrayLike,
        velocity_max: float | ArrayLike,
        eps: ArrayLike = 0.0,
        collision: Polygon | float = 1.0,
        measurement: Measurement = "shared",
    ) -> MultiAgentSystem:
        """N identical agents.

        :param n_agents: number of agents (at least 2).
        :param dynamics: every agent's dynamics.
        :param u_max: control limit ``|u| <= u_max`` per component (scalar or per axis).
        :param position_low: lower corner of the position domain (scalar or ``(2,)``).
        :param position_high: upper corner of the position domain.
        :param velocity_max: velocity domain ``|v| <= velocity_max``.
        :param eps: noise radius per state component (scalar or ``(4,)``).
        :param collision: a :class:`Polygon`, or the radius of an L-inf box.
        :param measurement: ``"shared"`` or ``"independent"``.
        """
        if int(n_agents) != n_agents or n_agents < 2:
            raise ValueError(f"n_agents: need a whole number of at least 2, got {n_agents!r}")
        n = int(n_agents)
        u = _array("u_max", u_max, (CONTROL_DIM,))
        if np.any(u < 0):
            raise ValueError(f"u_max: must be non-negative, got {u_max!r}")
        vmax = _array("velocity_max", velocity_max, (2,))
        if np.any(vmax < 0):
            raise ValueError(f"velocity_max: must be non-negative, got {velocity_max!r}")
        plo = _array("position_low", position_low, (2,))
        phi = _array("position_high", position_high, (2,))
        x_low = np.concatenate([plo, -vmax])
        x_high = np.concatenate([phi, vmax])
        if not isinstance(collision, Polygon):
            collision = Polygon.box(collision)
        return cls(
            A=np.repeat(dynamics.A[None], n, axis=0),
            B=np.repeat(dynamics.B[None], n, axis=0),
            c=np.repeat(dynamics.c[None], n, axis=0),
            u_low=np.tile(-u, (n, 1)),
            u_high=np.tile(u, (n, 1)),
            x_low=np.tile(x_low, (n, 1)),
            x_high=np.tile(x_high, (n, 1)),
            eps=_array("eps", eps, (STATE_DIM,))[None].repeat(n, axis=0),
            collision=collision,
            measurement=measurement,
            dynamics_names=(dynamics.name,) * n,
        )

    # -- sizes --------------------------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return int(self.A.shape[0])

    @property
    def state_dim(self) -> int:
        """Per-agent state size (4)."""
        return STATE_DIM

    @property
    def control_dim(self) -> int:
        """Per-agent control size (2)."""
        return CONTROL_DIM

    @property
    def joint_state_dim(self) -> int:
        """Size of the joint state, ``N * 4``: the input of every policy."""
        return self.n_agents * STATE_DIM

    @property
    def pairs(self) -> list[tuple[int, int]]:
        """All agent pairs ``(i, j)`` with ``i < j``, in lexicographic order."""
        return [(i, j) for i in range(self.n_agents) for j in range(i + 1, self.n_agents)]

    # -- batched maths (shapes (..., N, 4) / (..., N, 2)) -------------------------------------
    def step(self, x: NDArray, u: NDArray, *, clipped: bool = False) -> NDArray[np.float64]:
        """Exact next states ``A x + B clip(u, U) + c`` for arrays of shape ``(..., N, 4)``.

        The one closed-loop dynamics step of the package: the runtime shield's predictions and
        the verifier's checks call it, and the environment's compiled step computes the same
        operations (``(A x + B u) + c``, each sum in input order, one rounding per product and
        per addition), so both give the same bits (``tests/rebar_env/test_kernels.py``).

        :param x: states ``(..., N, 4)``.
        :param u: controls ``(..., N, 2)``.
        :param clipped: ``u`` is already in U (skips the clip); otherwise it is clipped.
        """
        if not clipped:
            u = self.clip_control(u)
        # Each sum in input order, one product and one addition at a time (no BLAS, no fused
        # multiply-add): the compiled step of the core (``rebar_env.kernels.advance``) computes
        # the same operations, so both give the same bits on every machine.
        a_t, b_t, c = self._step_matrices  # type: ignore[attr-defined]
        nxt = x[..., 0:1] * a_t[:, 0]
        for r in range(1, 4):
            nxt += x[..., r : r + 1] * a_t[:, r]
        bu = u[..., 0:1] * b_t[:, 0]
        bu += u[..., 1:2] * b_t[:, 1]
        nxt = nxt + bu  # not in place: x and u may broadcast to a larger shape
        nxt += c
        return nxt

    def clip_control(self, u: NDArray) -> NDArray[np.float64]:
        """Clip controls of shape ``(..., N, 2)`` to the box U of each agent (a new array)."""
        u = np.minimum(u, self.u_high)  # == np.clip for u without NaN, without its overhead
        return np.maximum(u, self.u_low, out=u)

    def clip_state(self, x: NDArray) -> NDArray[np.float64]:
        """Clip states of shape ``(..., N, 4)`` to the domain X."""
        return np.clip(x, self.x_low, self.x_high)

    def in_domain(self, x: NDArray, tol: float = 0.0) -> NDArray[np.bool_]:
        """Whether each joint state of shape ``(..., N, 4)`` lies in X (per agent: ``(..., N)``)."""
        return np.all((x >= self.x_low - tol) & (x <= self.x_high + tol), axis=-1)

    def measure(self, x: NDArray, rng: np.random.Generator) -> NDArray[np.float64]:
        """One noisy measurement ``clip(x + e, X)`` with ``e`` uniform in the eps box."""
        noise = rng.uniform(-1.0, 1.0, size=np.shape(x)) * self.eps
        return self.clip_state(x + noise)

    def relative_positions(self, x: NDArray) -> NDArray[np.float64]:
        """``p_j - p_i`` for every pair, shape ``(..., n_pairs, 2)``, in :attr:`pairs` order."""
        i, j = self.pair_index
        return x[..., j, POSITION] - x[..., i, POSITION]

    def in_collision(self, x: NDArray, tol: float = 0.0) -> NDArray[np.bool_]:
        """Whether each pair's relative position lies in the collision set: ``(..., n_pairs)``."""
        return self.collision.contains(self.relative_positions(x), tol=tol)

    @property
    def pair_index(self) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The pair list as two index arrays ``(i, j)`` (computed once; do not modify them)."""
        return self._pair_index  # type: ignore[attr-defined]

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """A JSON-ready description (the one written into certificates)."""
        return {
            "n_agents": self.n_agents,
            "state": ["x", "y", "vx", "vy"],
            "dynamics": list(self.dynamics_names),
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "c": self.c.tolist(),
            "u_low": self.u_low.tolist(),
            "u_high": self.u_high.tolist(),
            "x_low": self.x_low.tolist(),
            "x_high": self.x_high.tolist(),
            "eps": self.eps.tolist(),
            "collision": self.collision.to_dict(),
            "measurement": self.measurement,
        }

    @classmethod
    def from_dict(cls, data: dict) -> MultiAgentSystem:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming a missing or bad field."""
        required = ("A", "B", "c", "u_low", "u_high", "x_low", "x_high", "eps", "collision")
        if not isinstance(data, dict):
            raise ValueError("system: should be an object")
        for key in required:
            if key not in data:
                raise ValueError(f"system: missing field {key!r}")
        arrays = {}
        for key in required[:-1]:
            try:
                arrays[key] = np.asarray(data[key], dtype=float)
            except (TypeError, ValueError, OverflowError):
                raise ValueError(f"system: field {key!r} is not a numeric array") from None
        collision = data["collision"]
        if not isinstance(collision, dict):
            raise ValueError("system: field 'collision' should be an object")
        try:
            polygon = Polygon.from_dict(collision)
        except (TypeError, OverflowError):
            raise ValueError("system: field 'collision' is not a numeric polygon") from None
        measurement, names = data.get("measurement", "shared"), data.get("dynamics", ())
        if not isinstance(measurement, str):
            raise ValueError("system: field 'measurement' should be a string")
        if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
            raise ValueError("system: field 'dynamics' should be a list of names")
        return cls(**arrays, collision=polygon, measurement=measurement,
                   dynamics_names=tuple(names))  # fmt: skip

    def content_hash(self) -> str:
        """sha256 of the canonical JSON description: equal systems hash equal."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MultiAgentSystem):
            return NotImplemented
        return self.content_hash() == other.content_hash()

    def __hash__(self) -> int:
        return hash(self.content_hash())

    def __repr__(self) -> str:
        return (
            f"MultiAgentSystem(n_agents={self.n_agents}, dynamics={self.dynamics_names[0]!r}, "
            f"measurement={self.measurement!r}, collision={self.collision!r})"
        )
