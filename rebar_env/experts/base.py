"""What every scripted expert shares: observation checks, the integrator model, control limits.

An expert maps observations to controls for all agents at once. Agent ``i``'s observation is the
measured joint state ``obs[..., i, :]`` (``N * 4`` numbers, agent ``j``'s state
``[x, y, vx, vy]`` at ``4 j : 4 j + 4``). Experts are deterministic functions of the observation,
so their outputs can label behavior-cloning data, and they work on a whole batch with array maths.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.scenarios import Scenario
from rebar_env.system import MultiAgentSystem

__all__ = ["Expert", "IntegratorModel", "detect_integrators"]

DOUBLE_INTEGRATOR_VELOCITY_MARGIN = 0.1
"""Fraction of the velocity half-range a double-integrator expert keeps clear of the boundary."""

_TOL = 1e-9


@dataclass(frozen=True)
class IntegratorModel:
    """How each agent's control moves it, read from the system matrices.

    A *single integrator* (``A[2:, 2:] = 0``) moves by ``p' = p + g u``: the control is a velocity
    (scaled by the gain ``g``). A *double integrator* (``A = [[I, dt I], [0, I]]``,
    ``B[2:] = dt I``) changes its velocity by ``v' = v + dt u``.

    :param double: ``(N,)`` whether agent ``i`` is a double integrator.
    :param gain: ``(N,)`` velocity per unit control: ``g`` (single) or ``dt`` (double).
    :param record: ``(N,)`` for single integrators, the factor ``h`` in the recorded velocity
        ``v' = h u`` (0 when the velocity components are not driven by the control).
    """

    double: NDArray[np.bool_]
    gain: NDArray[np.float64]
    record: NDArray[np.float64]


def detect_integrators(system: MultiAgentSystem) -> IntegratorModel:
    """Classify every agent as a single or a double integrator from ``A`` and ``B``.

    :param system: the system description.
    :raises ValueError: an agent whose dynamics are neither (naming the agent).
    """
    eye = np.eye(2)
    double = np.zeros(system.n_agents, dtype=bool)
    gain = np.zeros(system.n_agents)
    record = np.zeros(system.n_agents)
    for i in range(system.n_agents):
        A, B = system.A[i], system.B[i]
        if not np.allclose(A[:2, :2], eye, atol=_TOL):
            raise ValueError(f"system: agent {i}: experts need A[:2, :2] = I (p' = p + ...)")
        if np.allclose(A[2:, 2:], 0.0, atol=_TOL):
            g = B[0, 0]
            if not (np.allclose(A[:2, 2:], 0.0, atol=_TOL) and np.allclose(B[:2], g * eye)):
                raise ValueError(
                    f"system: agent {i}: single integrator expected p' = p + g u with g > 0"
                )
            h = B[2, 0]
            record[i] = h if np.allclose(B[2:], h * eye, atol=_TOL) and h > 0 else 0.0
            gain[i] = g
        elif np.allclose(A[2:, 2:], eye, atol=_TOL):
            dt = B[2, 0]
            if not (np.allclose(A[:2, 2:], dt * eye, atol=_TOL) and np.allclose(B[2:], dt * eye)):
                raise ValueError(
                    f"system: agent {i}: double integrator expected p' = p + dt v + ..., "
                    "v' = v + dt u"
                )
            double[i] = True
            gain[i] = dt
        else:
            raise ValueError(
                f"system: agent {i}: dynamics are neither a single integrator (A[2:, 2:] = 0) "
                "nor a double integrator (A[2:, 2:] = I)"
            )
        if not gain[i] > 0:
            raise ValueError(f"system: agent {i}: the control must move the agent (gain > 0)")
    return IntegratorModel(double=double, gain=gain, record=record)


def _box_intersection(lo1, hi1, lo2, hi2):
    """``[lo1, hi1] ∩ [lo2, hi2]``; when they are disjoint, the point of box 1 nearest box 2."""
    lo = np.clip(lo2, lo1, hi1)
    hi = np.clip(hi2, lo1, hi1)
    return lo, hi


class Expert:
    """Base class: validates observations, zeroes static agents, clips to the control limits.

    Subclasses implement :meth:`_controls` for a batch of observations of selected agents.

    :param scenario: the scenario the expert plays (system, goals, obstacle, static agents).
    """

    name = "expert"

    def __init__(self, scenario: Scenario) -> None:
        if not isinstance(scenario, Scenario):
            raise ValueError(f"scenario: expected a Scenario, got {type(scenario).__name__}")
        self.scenario = scenario
        self.system = scenario.system
        self.n_agents = scenario.n_agents
        self.obs_dim = self.system.joint_state_dim
        self.integrators = detect_integrators(self.system)
        self._static = np.zeros(self.n_agents, dtype=bool)
        for i in scenario.static_agents:
            if not 0 <= int(i) < self.n_agents:
                raise ValueError(f"static_agents: agent {i} out of range 0..{self.n_agents - 1}")
            self._static[int(i)] = True

    # -- public API -----------------------------------------------------------------------------
    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        """Controls for every agent.

        :param obs: ``(B, N, D)`` or ``(N, D)``, agent ``i``'s observation at ``[..., i, :]``,
            ``D = N * 4``.
        :return: ``(B, N, 2)`` (or ``(N, 2)``) controls inside the control limits.
        :raises ValueError: wrong shape or non-finite observations.
        """
        y = self._check(
            obs,
            f"(B, {self.n_agents}, {self.obs_dim}) or ({self.n_agents}, {self.obs_dim})",
            agent_axis=True,
        )
        single = y.ndim == 2
        yb = y[None] if single else y
        u = self._finish(np.arange(self.n_agents), yb)
        return u[0] if single else u

    def agent_policy(self, agent: int) -> Callable[[ArrayLike], NDArray[np.float64]]:
        """Agent ``agent``'s expert alone: a policy ``(B, D) -> (B, 2)`` (or ``(D,) -> (2,)``).

        :param agent: agent index in ``0 .. N - 1``.
        :raises ValueError: agent out of range.
        """
        if int(agent) != agent or not 0 <= agent < self.n_agents:
            raise ValueError(f"agent: expected an index in 0..{self.n_agents - 1}, got {agent!r}")
        idx = np.array([int(agent)])

        def policy(obs: ArrayLike) -> NDArray[np.float64]:
            y = self._check(obs, f"(B, {self.obs_dim}) or ({self.obs_dim},)", agent_axis=False)
            single = y.ndim == 1
            yb = y[None, None] if single else y[:, None]
            u = self._finish(idx, yb)[:, 0]
            return u[0] if single else u

        policy.__name__ = f"{self.name}_agent_{int(agent)}"
        policy.__doc__ = f"The {self.name} expert's control for agent {int(agent)}."
        return policy

    # -- for subclasses ---------------------------------------------------------------------------
    def _controls(self, agents: NDArray[np.intp], obs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Controls ``(B, M, 2)`` of ``agents`` (``(M,)``) from their observations ``(B, M, D)``."""
        raise NotImplementedError

    def states(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Observations ``(..., D)`` as joint states ``(..., N, 4)``."""
        return obs.reshape(*obs.shape[:-1], self.n_agents, 4)

    def velocity_box(
        self, agents: NDArray[np.intp], v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The velocities each agent can take next step, a box ``(lo, hi)`` of shape ``(B, M, 2)``.

        Single integrators: ``g U`` (and the velocity domain, if the control is recorded there).
        Double integrators: ``v + dt U`` intersected with the velocity domain shrunk by the
        velocity noise and by :data:`DOUBLE_INTEGRATOR_VELOCITY_MARGIN` of its half-width, so the
        true next velocity stays strictly inside X; when the two are disjoint, the point
        of ``v + dt U`` nearest the domain.

        :param agents: ``(M,)`` agent indices.
        :param v: ``(B, M, 2)`` measured velocities of those agents.
        """
        sys, model = self.system, self.integrators
        g = model.gain[agents][:, None]
        ulo, uhi = sys.u_low[agents], sys.u_high[agents]
        vlo = sys.x_low[agents, 2:] + sys.eps[agents, 2:]
        vhi = sys.x_high[agents, 2:] - sys.eps[agents, 2:]
        mid = 0.5 * (sys.x_low[agents, 2:] + sys.x_high[agents, 2:])
        vlo, vhi = np.minimum(vlo, mid), np.maximum(vhi, mid)
        double = model.double[agents][:, None]
        # single integrator: g u with u in U and (if recorded) h u in the velocity domain
        h = model.record[agents][:, None]
        safe_h = np.where(h > 0, h, 1.0)
        s_lo, s_hi = _box_intersection(
            ulo, uhi, np.where(h > 0, vlo / safe_h, -np.inf), np.where(h > 0, vhi / safe_h, np.inf)
        )
        s_lo, s_hi = g * s_lo, g * s_hi
        # double integrator: v + dt u, inside the velocity domain less a margin, so a learner
        # that imitates this expert with a small error still keeps its true velocity strictly
        # inside X (a measurement on the boundary of X says little: it may have been clipped)
        keep = DOUBLE_INTEGRATOR_VELOCITY_MARGIN * (vhi - vlo) / 2.0
        r_lo, r_hi = v + g * ulo, v + g * uhi
        d_lo, d_hi = _box_intersection(r_lo, r_hi, vlo + keep, vhi - keep)
        lo = np.where(double, d_lo, s_lo)
        hi = np.where(double, d_hi, s_hi)
        return lo, hi

    def velocity_to_control(
        self, agents: NDArray[np.intp], v_new: NDArray[np.float64], v: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The control that makes ``agents`` move with ``v_new`` (``(B, M, 2)``) next step."""
        model = self.integrators
        g = model.gain[agents][:, None]
        base = np.where(model.double[agents][:, None], v, 0.0)
        return (v_new - base) / g

    # -- internals ------------------------------------------------------------------------------
    def _check(self, obs: ArrayLike, want: str, agent_axis: bool) -> NDArray[np.float64]:
        y = np.asarray(obs, dtype=np.float64)
        ok_ndim = (2, 3) if agent_axis else (1, 2)
        if (
            y.ndim not in ok_ndim
            or y.shape[-1] != self.obs_dim
            or (agent_axis and y.shape[-2] != self.n_agents)
        ):
            raise ValueError(f"obs: expected shape {want}, got {y.shape}")
        if not np.all(np.isfinite(y)):
            raise ValueError("obs: contains NaN or infinite values")
        return y

    def _finish(self, agents: NDArray[np.intp], obs: NDArray[np.float64]) -> NDArray[np.float64]:
        u = self._controls(agents, obs)
        u = np.clip(u, self.system.u_low[agents], self.system.u_high[agents])
        u = np.where(self._static[agents][:, None], 0.0, u)
        return u
