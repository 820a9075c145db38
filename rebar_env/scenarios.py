"""Named scenarios: a system description plus starts, goals, the expert and the episode length.

``SCENARIOS`` lists the names; :func:`make_scenario` builds one, with keyword overrides.

========================  =======  ============  =================================================
name                      agents   dynamics      what happens
========================  =======  ============  =================================================
``rvo-pair-si``           2        single int.   the paper's RVO pair: (1,5)->(9,5) and (5,1)->(5,9)
``rvo-pair-di``           2        double int.   the same with the double integrator, umax 2
``vector-field-10``       10       single int.   ten agents steer around an obstacle at the origin
``static-obstacle``       2        single int.   the paper's Fig. 2: agent 1 stays at the origin
``circle-swap``           any N    double int.   agents on a circle swap to the antipode
``crossing``              any N    double int.   two streams of agents cross at right angles
========================  =======  ============  =================================================
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rebar_env.fields import field_positions
from rebar_env.system import (
    MultiAgentSystem,
    double_integrator,
    single_integrator,
)

__all__ = ["Scenario", "SCENARIOS", "make_scenario"]


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything an episode needs besides the policies.

    :param name: the scenario's registered name.
    :param system: the system description (dynamics, limits, domain, noise, collision set).
    :param start_positions: nominal start position of each agent, ``(N, 2)``.
    :param start_jitter: starts are drawn uniformly in ``start_positions +- start_jitter``.
    :param goals: goal position of each agent, ``(N, 2)``.
    :param goal_radius: an agent within this L2 distance of its goal has reached it.
    :param expert: name of the scripted expert that solves it (see ``rebar_env.experts``).
    :param max_steps: episode length before truncation.
    :param view: rendering window in world coordinates ``(xmin, xmax, ymin, ymax)``.
    :param obstacle: centre of a static obstacle that experts steer around (vector-field), if any.
    :param static_agents: agents that never move (their expert action is zero).
    """

    name: str
    system: MultiAgentSystem
    start_positions: NDArray[np.float64]
    start_jitter: float
    goals: NDArray[np.float64]
    goal_radius: float
    expert: str
    max_steps: int
    view: tuple[float, float, float, float]
    obstacle: tuple[float, float] | None = None
    static_agents: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        n = self.system.n_agents
        for field_name in ("start_positions", "goals"):
            arr = np.asarray(getattr(self, field_name), dtype=np.float64)
            if arr.shape != (n, 2) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{field_name}: expected finite shape ({n}, 2), got {arr.shape}")
            object.__setattr__(self, field_name, arr)
        if not np.isfinite(self.start_jitter) or self.start_jitter < 0:
            raise ValueError(f"start_jitter: must be >= 0, got {self.start_jitter!r}")
        if not np.isfinite(self.goal_radius) or self.goal_radius <= 0:
            raise ValueError(f"goal_radius: must be > 0, got {self.goal_radius!r}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"max_steps: need a whole number >= 1, got {self.max_steps!r}")

    @property
    def n_agents(self) -> int:
        """Number of agents."""
        return self.system.n_agents

    def sample_initial_states(
        self, rng: np.random.Generator, batch: int | None = None
    ) -> NDArray[np.float64]:
        """Initial joint states ``(N, 4)`` or ``(batch, N, 4)``: jittered starts, zero velocity."""
        n = self.system.n_agents
        shape = (n, 2) if batch is None else (batch, n, 2)
        jitter = rng.uniform(-1.0, 1.0, size=shape)
        jitter *= self.start_jitter
        x = np.zeros((*shape[:-1], 4))
        np.add(self.start_positions, jitter, out=x[..., :2])  # zero velocities
        if self.static_agents:
            static = list(self.static_agents)
            x[..., static, :2] = self.start_positions[static]
        return self.system.clip_state(x)


def _rvo_pair(dynamics: str, **kw: Any) -> Scenario:
    si = dynamics == "si"
    system = MultiAgentSystem.homogeneous(
        2,
        single_integrator() if si else double_integrator(kw.pop("dt", 1.0)),
        u_max=kw.pop("u_max", 1.0 if si else 2.0),
        position_low=0.0,
        position_high=10.0,
        velocity_max=1.0,
        eps=kw.pop("eps", [0.5, 0.5, 0.0, 0.0]),
        collision=kw.pop("collision", 1.0),
        measurement=kw.pop("measurement", "shared"),
    )
    return Scenario(
        name=f"rvo-pair-{dynamics}",
        system=system,
        start_positions=np.array([[1.0, 5.0], [5.0, 1.0]]),
        start_jitter=kw.pop("start_jitter", 0.5),
        goals=np.array([[9.0, 5.0], [5.0, 9.0]]),
        goal_radius=kw.pop("goal_radius", 0.5),
        expert="rvo",
        max_steps=kw.pop("max_steps", 30 if si else 40),
        view=(-0.5, 10.5, -0.5, 10.5),
        **kw,
    )


def _vector_field(n_agents: int = 10, **kw: Any) -> Scenario:
    # The field steers every agent around the obstacle and fans it out by ~4-7 in |y|, so a single
    # column at x = -8 (y spacing 1.33 < collision box 1 + noise) collides at the start and leaves
    # the domain. Two columns (x = -9 and x = -6), y spacing 2, offset by 1 between columns, keep
    # the noise-free field collision-free and inside [-10, 10]^2 for 12 steps (the front column
    # has passed the obstacle, the back one is beside it). Goals are where the noise-free field
    # takes each agent in max_steps (the field has no goal of its own).
    system = MultiAgentSystem.homogeneous(
        n_agents,
        single_integrator(),
        u_max=kw.pop("u_max", 1.0),
        position_low=-10.0,
        position_high=10.0,
        velocity_max=1.0,
        eps=kw.pop("eps", [0.5, 0.5, 0.0, 0.0]),
        collision=kw.pop("collision", 1.0),
        measurement=kw.pop("measurement", "shared"),
    )
    n_a = (n_agents + 1) // 2
    n_b = n_agents - n_a
    ya = (np.arange(n_a) - (n_a - 1) / 2.0) * 2.0 - 0.5
    yb = (np.arange(n_b) - (n_b - 1) / 2.0) * 2.0 + 0.5
    starts = np.concatenate(
        [np.stack([np.full(n_a, -9.0), ya], 1), np.stack([np.full(n_b, -6.0), yb], 1)]
    )
    order = np.argsort(starts[:, 1], kind="stable")  # agents numbered bottom to top
    starts = starts[order]
    max_steps = int(kw.pop("max_steps", 12))
    return Scenario(
        name="vector-field-10" if n_agents == 10 else f"vector-field-{n_agents}",
        system=system,
        start_positions=starts,
        start_jitter=kw.pop("start_jitter", 0.3),
        goals=kw.pop("goals", field_positions(starts, max_steps)),
        goal_radius=kw.pop("goal_radius", 1.0),
        expert="vector_field",
        max_steps=max_steps,
        view=(-10.5, 10.5, -10.5, 10.5),
        obstacle=(0.0, 0.0),
        **kw,
    )


def _static_obstacle(**kw: Any) -> Scenario:
    # Agent 0 follows the field from (-8, 1) around the static agent 1 at the origin. The field
    # never returns to y = 0 (it reaches x = 8 at y ~ 7.6 after 19 steps) and a start jitter of 1
    # would flip the side it passes on, so the goal is the noise-free endpoint, the jitter 0.3,
    # and the episode ends before the agent leaves [-10, 10]^2.
    system = MultiAgentSystem.homogeneous(
        2,
        single_integrator(),
        u_max=kw.pop("u_max", 1.0),
        position_low=-10.0,
        position_high=10.0,
        velocity_max=1.0,
        eps=kw.pop("eps", [0.5, 0.5, 0.0, 0.0]),
        collision=kw.pop("collision", 1.0),
        measurement=kw.pop("measurement", "shared"),
    )
    starts = np.array([[-8.0, 1.0], [0.0, 0.0]])
    # Agent 1 *is* the obstacle: its domain is the single state (0, 0, 0, 0) and it is known
    # exactly (no noise), as in the paper's Fig. 2. Left free in X, the pair could never be
    # verified: the field steers around the world origin, not around agent 1.
    pinned = dict(
        x_low=system.x_low.copy(), x_high=system.x_high.copy(), eps=system.eps.copy()
    )
    pinned["x_low"][1] = pinned["x_high"][1] = np.concatenate([starts[1], [0.0, 0.0]])
    pinned["eps"][1] = 0.0
    system = replace(system, **pinned)
    max_steps = int(kw.pop("max_steps", 19))
    goals = field_positions(starts[:1], max_steps)
    return Scenario(
        name="static-obstacle",
        system=system,
        start_positions=starts,
        start_jitter=kw.pop("start_jitter", 0.3),
        goals=kw.pop("goals", np.concatenate([goals, starts[1:]])),
        goal_radius=kw.pop("goal_radius", 1.0),
        expert="vector_field",
        max_steps=max_steps,
        view=(-10.5, 10.5, -10.5, 10.5),
        obstacle=(0.0, 0.0),
        static_agents=(1,),
        **kw,
    )


def _di_system(n_agents: int, extent: float, kw: dict) -> MultiAgentSystem:
    return MultiAgentSystem.homogeneous(
        n_agents,
        double_integrator(kw.pop("dt", 0.5)),
        u_max=kw.pop("u_max", 1.0),
        position_low=-extent,
        position_high=extent,
        velocity_max=kw.pop("velocity_max", 1.0),
        eps=kw.pop("eps", [0.1, 0.1, 0.0, 0.0]),
        collision=kw.pop("collision", 0.5),
        measurement=kw.pop("measurement", "shared"),
    )


def _circle_swap(n_agents: int = 4, **kw: Any) -> Scenario:
    radius = float(kw.pop("radius", max(5.0, 0.75 * n_agents)))
    extent = radius + 2.0
    system = _di_system(n_agents, extent, kw)
    angles = 2.0 * np.pi * np.arange(n_agents) / n_agents
    starts = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    dt = float(system.B[0, 2, 0])
    return Scenario(
        name="circle-swap",
        system=system,
        start_positions=starts,
        start_jitter=kw.pop("start_jitter", 0.2),
        goals=-starts,
        goal_radius=kw.pop("goal_radius", 0.5),
        expert="rvo",
        max_steps=kw.pop("max_steps", int(np.ceil(4.0 * radius / dt)) + 20),
        view=(-extent, extent, -extent, extent),
        **kw,
    )


def _crossing(n_agents: int = 4, **kw: Any) -> Scenario:
    n_a = (n_agents + 1) // 2
    n_b = n_agents - n_a
    spacing = float(kw.pop("spacing", 2.0))
    half = 6.0
    extent = max(half + 2.0, spacing * max(n_a, n_b) / 2.0 + 2.0)
    system = _di_system(n_agents, extent, kw)
    off_a = (np.arange(n_a) - (n_a - 1) / 2.0) * spacing
    off_b = (np.arange(n_b) - (n_b - 1) / 2.0) * spacing
    starts = np.concatenate(
        [np.stack([np.full(n_a, -half), off_a], 1), np.stack([off_b, np.full(n_b, -half)], 1)]
    )
    goals = np.concatenate(
        [np.stack([np.full(n_a, half), off_a], 1), np.stack([off_b, np.full(n_b, half)], 1)]
    )
    dt = float(system.B[0, 2, 0])
    return Scenario(
        name="crossing",
        system=system,
        start_positions=starts,
        start_jitter=kw.pop("start_jitter", 0.2),
        goals=goals,
        goal_radius=kw.pop("goal_radius", 0.5),
        expert="rvo",
        max_steps=kw.pop("max_steps", int(np.ceil(4.0 * half / dt)) + 20),
        view=(-extent, extent, -extent, extent),
        **kw,
    )


_BUILDERS = {
    "rvo-pair-si": lambda **kw: _rvo_pair("si", **kw),
    "rvo-pair-di": lambda **kw: _rvo_pair("di", **kw),
    "vector-field-10": lambda **kw: _vector_field(kw.pop("n_agents", 10), **kw),
    "static-obstacle": _static_obstacle,
    "circle-swap": lambda **kw: _circle_swap(kw.pop("n_agents", 4), **kw),
    "crossing": lambda **kw: _crossing(kw.pop("n_agents", 4), **kw),
}

SCENARIOS: tuple[str, ...] = tuple(_BUILDERS)
"""The registered scenario names."""

_FIXED_SIZE = {"rvo-pair-si", "rvo-pair-di", "static-obstacle"}


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """Build the scenario ``name`` with optional overrides.

    :param name: one of :data:`SCENARIOS`.
    :param overrides: ``n_agents`` (``circle-swap``, ``crossing``, ``vector-field-10``),
        ``u_max``, ``eps``, ``collision`` (a :class:`Polygon` or box radius), ``measurement``,
        ``dt`` (double integrators), ``max_steps``, ``start_jitter``, ``goal_radius``, ...
    :raises ValueError: unknown name or override.
    """
    if name not in _BUILDERS:
        raise ValueError(f"scenario: unknown name {name!r}; known: {', '.join(SCENARIOS)}")
    if name in _FIXED_SIZE and "n_agents" in overrides:
        if overrides.pop("n_agents") != 2:
            raise ValueError(f"n_agents: scenario {name!r} has exactly 2 agents")
    try:
        return _BUILDERS[name](**dict(overrides))
    except TypeError as err:
        raise ValueError(f"scenario {name!r}: bad override ({err})") from None


def with_system(scenario: Scenario, system: MultiAgentSystem) -> Scenario:
    """A copy of ``scenario`` with another system description (same number of agents)."""
    if system.n_agents != scenario.n_agents:
        raise ValueError(
            f"system: scenario {scenario.name!r} has {scenario.n_agents} agents, "
            f"got a system with {system.n_agents}"
        )
    return replace(scenario, system=system)
