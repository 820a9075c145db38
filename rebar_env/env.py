"""The PettingZoo parallel environment: N agents of a scenario, one policy input per agent.

``parallel_env(scenario, render_mode, **overrides)`` builds a :class:`RebarParallelEnv`; ``env``
gives the AEC version (``parallel_to_aec``); ``raw_env`` is the parallel class itself. Every
scenario is also in PettingZoo's registry as ``rebar/<Name>-v0`` (see :data:`ENVIRONMENTS`), so
``pettingzoo.make("parallel", "rebar/CircleSwap-v0", n_agents=10)`` works after
``import rebar_env``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from numpy.typing import NDArray
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from rebar_env.actions import as_controls, nonfinite_error
from rebar_env.core import BatchedCore, RewardConfig
from rebar_env.rendering import Renderer
from rebar_env.scenarios import SCENARIOS, Scenario, make_scenario
from rebar_env.system import MEASUREMENT_MODELS
from rebar_env.unrolled import control_gatherer, dict_builder

StepReturn = tuple[
    dict[str, NDArray[np.float32]],
    dict[str, float],
    dict[str, bool],
    dict[str, bool],
    dict[str, dict[str, Any]],
]
"""What :meth:`RebarParallelEnv.step` returns: observations, rewards, terminations, truncations
and infos, one entry per agent."""

__all__ = [
    "ENVIRONMENTS",
    "ENV_IDS",
    "RebarParallelEnv",
    "env",
    "env_id",
    "parallel_env",
    "raw_env",
    "resolve_scenario",
]


def resolve_scenario(
    scenario: str | Scenario, measurement: str | None = None, **overrides: Any
) -> Scenario:
    """A :class:`Scenario` from a name (with overrides) or an instance.

    :param scenario: a name in :data:`rebar_env.SCENARIOS` or a ready :class:`Scenario`.
    :param measurement: ``"shared"`` or ``"independent"``; ``None`` keeps the scenario's.
    :param overrides: passed to :func:`make_scenario` (only with a name).
    :raises ValueError: unknown name, bad override, overrides with an instance, bad measurement.
    """
    if measurement is not None and measurement not in MEASUREMENT_MODELS:
        raise ValueError(f"measurement: expected one of {MEASUREMENT_MODELS}, got {measurement!r}")
    if isinstance(scenario, Scenario):
        if overrides:
            raise ValueError(
                f"scenario: overrides {sorted(overrides)} need a scenario name, not an instance"
            )
        if measurement is not None and measurement != scenario.system.measurement:
            system = dataclasses.replace(scenario.system, measurement=measurement)
            scenario = dataclasses.replace(scenario, system=system)
        return scenario
    if not isinstance(scenario, str):
        raise ValueError(f"scenario: expected a name or a Scenario, got {type(scenario).__name__}")
    if measurement is not None:
        overrides["measurement"] = measurement
    return make_scenario(scenario, **overrides)


class RebarParallelEnv(ParallelEnv):
    """N agents with linear dynamics drive to their goals without colliding.

    ## Description

    Each agent ``i`` has the state ``[x, y, vx, vy]`` and moves by the scenario's exact linear
    dynamics ``x' = A_i x + B_i u + c_i`` (single or double integrator). Two agents collide when
    their relative position ``p_j - p_i`` lies in the collision polygon (an L-inf box by
    default). The policies see a noisy measurement of the *joint* state, as in the ReBAR paper
    (``Y_t = X_t + E`` with ``|E| <= eps``, clipped to the domain X), so a ReLU policy trained
    here can be verified collision-free by ``shield``. The system description is
    :attr:`system` (a :class:`rebar_env.MultiAgentSystem`); the scenario is :attr:`scenario`.

    ## Action Space

    For every agent ``Box(u_low_i, u_high_i, (2,), float32)``: the control ``u`` (an
    acceleration for the double integrator, a velocity for the single integrator). Actions
    outside the limits are clipped. A missing agent, a wrong shape or a NaN/inf raises a
    ``ValueError`` naming the agent.

    ## Observation Space

    For every agent ``Box(x_low, x_high, (4 N,), float32)``: the measured joint state
    ``[x_0, y_0, vx_0, vy_0, x_1, ...]`` in fixed agent order, each component the true value
    plus noise uniform in ``[-eps, eps]``, then clipped to X. With ``measurement="shared"`` (the
    default and the paper's model) one measurement per step is given to every agent; with
    ``"independent"`` each agent gets its own draw. The true joint state is ``state()`` (flat,
    ``state_space`` unbounded: it can leave X) and :attr:`true_state` ``(N, 4)``.

    ## Rewards

    Per agent and step: the decrease of the L2 distance to its goal, minus
    ``collision_penalty`` (default 5) on a step the agent is in a collision, minus
    ``control_cost * |u|^2`` (default 0.01) of the applied control. ``infos[agent]`` holds
    ``cost`` (1.0 on a step the agent is in a collision, the safety-gymnasium convention),
    ``state`` (its true state, 4 floats), ``goal_reached``, ``collided`` and ``out_of_domain``
    (its true state is outside X, which voids the verifier's guarantee).

    ## Starting State

    The scenario's start positions jittered uniformly by ``start_jitter``, zero velocity.

    ## Episode End

    Agents are never removed mid-episode: every learner sees the fixed agent set. The episode
    *terminates* (for all agents) when every agent is within ``goal_radius`` of its goal at the
    same step, or on the first collision if ``terminate_on_collision=True``. It is *truncated*
    after ``max_steps`` steps. Afterwards ``agents`` is empty until ``reset``.

    ## Arguments

    ```python
    rebar_env.parallel_env(scenario="rvo-pair-si", render_mode=None, measurement=None,
                           max_steps=None, terminate_on_collision=False, rewards=None,
                           render_size=512, trail_length=20, **scenario_overrides)
    ```

    * ``scenario``: a name in ``rebar_env.SCENARIOS`` or a :class:`rebar_env.Scenario`.
    * ``render_mode``: ``None``, ``"human"`` or ``"rgb_array"``.
    * ``measurement``: ``"shared"`` or ``"independent"`` (recorded in ``system.measurement``).
    * ``max_steps``: episode length; default the scenario's (``max_cycles`` is an alias).
    * ``terminate_on_collision``: end the episode on the first collision.
    * ``rewards``: a :class:`rebar_env.core.RewardConfig` or a dict of its weights.
    * ``render_size``, ``trail_length``: frame size in pixels, trail length in steps.
    * ``scenario_overrides``: passed to :func:`rebar_env.make_scenario` (``n_agents``,
      ``u_max``, ``eps``, ``collision``, ``dt``, ...).

    Rendering: :attr:`renderer` is a :class:`rebar_env.rendering.Renderer`; use its
    ``set_overlay(polygons=..., highlighted_pairs=...)`` or append to ``renderer.overlays``.

    ## Version History

    * v0: initial version.
    """

    metadata: dict[str, Any] = {
        "name": "rebar_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Scenario = "rvo-pair-si",
        render_mode: str | None = None,
        *,
        measurement: str | None = None,
        max_steps: int | None = None,
        terminate_on_collision: bool = False,
        rewards: RewardConfig | dict[str, float] | None = None,
        render_size: int = 512,
        trail_length: int = 20,
        max_cycles: int | None = None,
        **scenario_overrides: Any,
    ) -> None:
        self.metadata = {
            k: (list(v) if isinstance(v, list) else v) for k, v in type(self).metadata.items()
        }
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if max_cycles is not None:
            if max_steps is not None and max_steps != max_cycles:
                raise ValueError("max_cycles: an alias of max_steps, give only one of them")
            max_steps = max_cycles
        if max_steps is not None and isinstance(scenario, str):
            scenario_overrides["max_steps"] = max_steps
        self.scenario = resolve_scenario(scenario, measurement, **scenario_overrides)
        if max_steps is not None and max_steps != self.scenario.max_steps:
            self.scenario = dataclasses.replace(self.scenario, max_steps=max_steps)
        self.system = self.scenario.system
        self.render_mode = render_mode
        self.core = BatchedCore(
            self.scenario,
            1,
            max_steps=max_steps,
            terminate_on_collision=terminate_on_collision,
            rewards=rewards,
        )
        self.max_steps = self.core.max_steps
        n = self.scenario.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        low = self.system.x_low.reshape(-1).astype(np.float32)
        high = self.system.x_high.reshape(-1).astype(np.float32)
        self.observation_spaces = {
            a: spaces.Box(low=low, high=high, dtype=np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(
                low=self.system.u_low[i].astype(np.float32),
                high=self.system.u_high[i].astype(np.float32),
                dtype=np.float32,
            )
            for i, a in enumerate(self.possible_agents)
        }
        self.state_space = spaces.Box(
            low=-np.inf, high=np.inf, shape=(self.system.joint_state_dim,), dtype=np.float64
        )
        self.renderer = Renderer(
            self.scenario,
            render_mode or "rgb_array",
            size=render_size,
            trail_length=trail_length,
            render_fps=self.metadata["render_fps"],
        )
        self._action_buf = np.zeros((1, n, 2))
        self._action_row = self._action_buf[0]
        self._all_finite = self.core._kernels.all_finite  # compiled: no NaN or inf in (1, N, 2)
        self._build_dicts = dict_builder(self.possible_agents)
        self._gather = control_gatherer(self.possible_agents)
        self._zero_rewards = [0.0] * n
        self._np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None

    # -- spaces (the same objects every call) -------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        """The observation space of ``agent`` (created once)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The action space of ``agent`` (created once)."""
        return self.action_spaces[agent]

    # -- seeding ------------------------------------------------------------------------------
    @property
    def np_random(self) -> np.random.Generator:
        """The environment's generator (starts and measurement noise); seeded by ``reset``.

        Reading it steps the generator back over the noise the core drew ahead
        (:attr:`BatchedCore.rng`), so draws from it continue the stream of one draw per step.
        """
        if self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random()
            self.core.rng = self._np_random
        elif self.core._rng is self._np_random:
            self.core._sync_rng()
        return self._np_random

    # -- the API ------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        """Start an episode.

        :param seed: seeds the environment's generator (starts and noise) when given.
        :param options: ``{"initial_state": (N, 4) array}`` starts from that true joint state;
            other keys are ignored.
        :return: observations and infos per agent.
        """
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        rng = self.np_random
        initial = None
        if options and options.get("initial_state") is not None:
            initial = options["initial_state"]
        obs = self.core.reset(rng, initial_state=initial)
        self.agents = list(self.possible_agents)
        self.renderer.reset_trails()
        if self.render_mode is not None:
            self.renderer.record(self.core.state[0])
        observations = dict(zip(self.agents, obs[0], strict=False))  # N rows for N agents
        core = self.core
        flags = core._flags_out.tolist()  # the reset's flags (as after a step)
        infos = self._build_dicts(obs[0], self._zero_rewards, flags, core.state[0].copy())[4]
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(
        self, actions: dict[str, Any]
    ) -> StepReturn:
        """Apply every agent's control and advance one step.

        :param actions: one control ``(2,)`` per agent in :attr:`agents`.
        :raises ValueError: a missing or unknown agent, a wrong shape, complex, string or
            other non-real values, NaN or inf (naming it; :func:`rebar_env.actions.as_controls`).
        :raises RuntimeError: the episode has ended (call ``reset``).
        """
        if not self.agents:
            raise RuntimeError("step: the episode has ended (or never started); call reset()")
        if not self._gather(actions, self._action_row):  # not the common case: check it all
            as_controls(actions, self.possible_agents, out=self._action_row, finite=False)
        k = self.core._advance_row(self._action_buf)  # -1: a NaN or infinite control
        if k < 0:
            raise nonfinite_error(self._action_row, self.possible_agents)
        return self._outputs(k)

    # -- the array level (for wrappers that hold the controls as an array) --------------------
    def action_array(self, actions: dict[str, Any]) -> NDArray[np.float64]:
        """The validated controls of an action dict, ``(1, N, 2)`` float64 in agent order.

        The checks of :meth:`step` (which makes the same :func:`~rebar_env.actions.as_controls`
        call and leaves the NaN/inf test to the compiled step), for a wrapper that builds its own
        array and must raise the same errors. The result is the env's own buffer, which the next
        call overwrites: copy it to keep it.

        :param actions: one control ``(2,)`` per agent.
        :raises ValueError: a missing or unknown agent, a wrong shape, complex, string or
            other non-real values, NaN or inf (naming it; :func:`rebar_env.actions.as_controls`).
        """
        buf = self._action_buf
        as_controls(actions, self.possible_agents, out=self._action_row, finite=False)
        if not self._all_finite(buf):  # compiled
            raise nonfinite_error(self._action_row, self.possible_agents)
        return buf

    def step_array(self, controls: NDArray[np.float64]) -> StepReturn:
        """:meth:`step` from an array of controls, without :meth:`action_array`'s checks.

        For callers that validated the controls already (the runtime shield checks a learner's
        proposals and applies clipped proposals or backup actions). The contract: ``controls``
        is a real ``(1, N, 2)`` array in agent order (copied only if it is not C-contiguous
        float64) and the episode is running (``agents`` is not empty); it is not kept. Anything
        else is undefined: use :meth:`step`.

        :param controls: the controls; clipped to U before use, like :meth:`step`'s.
        :return: the same five dicts as :meth:`step`.
        :raises ValueError: a NaN or infinite control (naming the agent).
        """
        controls = np.ascontiguousarray(controls, dtype=np.float64)  # no copy if it is already
        k = self.core._advance_row(controls)
        if k < 0:
            raise nonfinite_error(controls[0], self.possible_agents)
        return self._outputs(k)

    def _outputs(self, k: int) -> StepReturn:
        """The five dicts of the step that wrote the core's row ``k``."""
        core = self.core
        flags = core._flags_out.tolist()  # [terminated, truncated, goal (N), collided, ood]
        out = self._build_dicts(
            core._orows[k, 0], core._rew_out.tolist(), flags, core._v_state[k, 0].copy()
        )
        if self.render_mode is not None:
            self.renderer.record(core.state[0])
            if self.render_mode == "human":
                self.render()
        if flags[0] or flags[1]:
            self.agents = []
        return out

    def render(self) -> NDArray[np.uint8] | None:
        """A frame (``rgb_array``), a window update (``human``), or ``None`` with a warning."""
        if self.render_mode is None:
            import warnings

            warnings.warn(
                "render: called without a render_mode; pass render_mode='rgb_array' or 'human'",
                stacklevel=2,
            )
            return None
        return self.renderer.render(
            self.core.state[0], self.core.pair_collided[0], int(self.core.steps[0])
        )

    def close(self) -> None:
        """Close the render window, if any."""
        self.renderer.close()

    def state(self) -> NDArray[np.float64]:
        """The true joint state, flattened ``(4 N,)`` (a copy)."""
        return self.core.state[0].reshape(-1).copy()

    @property
    def true_state(self) -> NDArray[np.float64]:
        """The true joint state ``(N, 4)`` (a copy)."""
        return self.core.state[0].copy()

    @property
    def measured_state(self) -> NDArray[np.float64]:
        """The current measurement(s) ``(M, N, 4)``, ``M = 1`` shared or ``N`` independent (a
        copy)."""
        return self.core.measured[0].copy()

    @property
    def measurement(self) -> NDArray[np.float64]:
        """The current measurement(s) ``(M, N, 4)`` float64, a view without a copy (for a
        wrapper's per-step check): treat it as read-only. The core replaces its arrays at every
        step, so a view kept from an earlier step keeps that step's values. ``M = 1`` shared or
        ``N`` independent; the observations are these values rounded to float32."""
        return self.core.measured[0]

    @property
    def pair_collisions(self) -> NDArray[np.bool_]:
        """Per pair (in :attr:`MultiAgentSystem.pairs` order), whether its relative position is in
        the collision set at the current state: ``(P,)`` bool, a view: treat it as read-only."""
        return self.core.pair_collided[0]

    def __repr__(self) -> str:
        return (
            f"RebarParallelEnv(scenario={self.scenario.name!r}, n_agents={self.scenario.n_agents},"
            f" measurement={self.system.measurement!r}, render_mode={self.render_mode!r})"
        )


def parallel_env(
    scenario: str | Scenario = "rvo-pair-si", render_mode: str | None = None, **overrides: Any
) -> RebarParallelEnv:
    """The PettingZoo parallel environment of a scenario.

    :param scenario: a name in :data:`rebar_env.SCENARIOS` or a :class:`Scenario`.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    :param overrides: env options (``measurement``, ``max_steps``, ``terminate_on_collision``,
        ``rewards``, ``render_size``, ``trail_length``) and scenario overrides for
        :func:`make_scenario`.
    """
    return RebarParallelEnv(scenario, render_mode, **overrides)


def env(scenario: str | Scenario = "rvo-pair-si", render_mode: str | None = None, **overrides: Any):
    """The AEC version (``parallel_to_aec(parallel_env(...))``), the PettingZoo ``env()``."""
    return parallel_to_aec(parallel_env(scenario, render_mode, **overrides))


raw_env = RebarParallelEnv
"""The unwrapped (parallel) environment class, as PettingZoo modules name it."""


def env_id(scenario: str) -> str:
    """The registry id of a scenario name, e.g. ``"rvo-pair-si" -> "rebar/RvoPairSI-v0"``."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: unknown name {scenario!r}; known: {', '.join(SCENARIOS)}")
    words = []
    for w in scenario.split("-"):
        words.append(w.upper() if w in ("si", "di") else w.capitalize())
    return f"rebar/{''.join(words)}-v0"


ENV_IDS: dict[str, str] = {name: env_id(name) for name in SCENARIOS}
"""Scenario name -> registry id (the same ids in PettingZoo's and Gymnasium's registries)."""

ENVIRONMENTS: dict[str, Callable[..., RebarParallelEnv]] = {
    env_id(name): functools.partial(parallel_env, name) for name in SCENARIOS
}
"""Registry id -> parallel-env factory (``ENVIRONMENTS["rebar/CircleSwap-v0"](n_agents=10)``)."""


def _register_pettingzoo() -> None:
    import pettingzoo

    if not hasattr(pettingzoo, "register"):  # PettingZoo < 1.28 has no registry (AgileRL pins
        return  # pettingzoo<1.27): the envs are made by ``parallel_env`` and ENVIRONMENTS alone
    for name in SCENARIOS:
        eid = env_id(name)
        if eid not in pettingzoo.parallel_registry:
            pettingzoo.register(
                "parallel", eid, entry_point="rebar_env.env:parallel_env", kwargs={"scenario": name}
            )
        if eid not in pettingzoo.aec_registry:
            pettingzoo.register(
                "aec", eid, entry_point="rebar_env.env:env", kwargs={"scenario": name}
            )


_register_pettingzoo()
