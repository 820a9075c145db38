"""A Gymnasium single-agent view: one controller for the joint action of all agents.

Registered for every scenario under the same ids as the PettingZoo registry
(:data:`rebar_env.env.ENV_IDS`, e.g. ``gymnasium.make("rebar/RvoPairSI-v0")``), and also as
``rebar/Rebar-v0`` with a ``scenario`` keyword.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from rebar_env.env import ENV_IDS, RebarParallelEnv
from rebar_env.scenarios import Scenario

__all__ = ["GENERIC_ID", "RebarGymEnv", "register_gymnasium"]

GENERIC_ID = "rebar/Rebar-v0"


class RebarGymEnv(gymnasium.Env):
    """All agents of a scenario driven by one controller (the centralised view of the task).

    ## Description

    The same world as :class:`rebar_env.env.RebarParallelEnv`, seen by one policy that outputs
    every agent's control. Useful for single-agent RL libraries and ``check_env``; the policy
    input is exactly what each agent of the multi-agent env sees with the shared measurement.

    ## Action Space

    ``Box(u_low, u_high, (2 N,), float32)``: the concatenated controls ``[ux_0, uy_0, ux_1,
    ...]``. Out-of-limit values are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation Space

    ``Box(x_low, x_high, (4 N,), float32)``: the shared measured joint state (true state plus
    noise uniform in ``[-eps, eps]``, clipped to X).

    ## Rewards

    The sum over agents of the multi-agent rewards (progress to the goal, minus the collision
    penalty, minus the control cost). ``info["cost"]`` is 1.0 on a step with any collision;
    ``info`` also holds ``state`` (true joint state ``(N, 4)``), ``goal_reached``,
    ``collided``, ``out_of_domain`` (``(N,)`` bools) and ``pair_collided`` (``(P,)``).

    ## Starting State

    The scenario's starts, jittered by ``start_jitter``, zero velocity.

    ## Episode End

    Terminated when all agents are at their goals at the same step (or on a collision with
    ``terminate_on_collision=True``); truncated after ``max_steps`` steps.

    ## Arguments

    ```python
    gymnasium.make("rebar/RvoPairSI-v0", render_mode=None, **options)
    gymnasium.make("rebar/Rebar-v0", scenario="circle-swap", n_agents=6)
    ```

    ``options`` are those of :func:`rebar_env.parallel_env` (scenario overrides, ``max_steps``,
    ``terminate_on_collision``, ``rewards``, ...). ``measurement`` must be ``"shared"``.

    ## Version History

    * v0: initial version.
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str | Scenario = "rvo-pair-si",
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        self.metadata = {
            k: (list(v) if isinstance(v, list) else v) for k, v in type(self).metadata.items()
        }
        self._par = RebarParallelEnv(scenario, render_mode, **options)
        if self._par.system.measurement != "shared":
            raise ValueError(
                "measurement: the single-agent view needs the 'shared' measurement model, "
                f"got {self._par.system.measurement!r}"
            )
        self.scenario = self._par.scenario
        self.system = self._par.system
        self.core = self._par.core
        self.renderer = self._par.renderer
        self.render_mode = render_mode
        self.n_agents = self.scenario.n_agents
        self.observation_space = spaces.Box(
            low=self.system.x_low.reshape(-1).astype(np.float32),
            high=self.system.x_high.reshape(-1).astype(np.float32),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(
            low=self.system.u_low.reshape(-1).astype(np.float32),
            high=self.system.u_high.reshape(-1).astype(np.float32),
            dtype=np.float32,
        )
        self._action_shape = (1, self.n_agents, 2)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode; ``options={"initial_state": (N, 4)}`` fixes the true start."""
        super().reset(seed=seed)
        initial = None
        if options and options.get("initial_state") is not None:
            initial = options["initial_state"]
        self.core.reset(self.np_random, initial_state=initial)
        self.renderer.reset_trails()
        if self.render_mode is not None:
            self.renderer.record(self.core.state[0])
        if self.render_mode == "human":
            self.render()
        return self.core.shared_obs[0], self._info()

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Apply the joint control ``(2 N,)``."""
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action: not a numeric array: {action!r}") from None
        if u.shape != (2 * self.n_agents,):
            raise ValueError(f"action: expected shape ({2 * self.n_agents},), got {u.shape}")
        _, rew, term, trunc, _ = self.core.step(u.reshape(self._action_shape))
        if self.render_mode is not None:
            self.renderer.record(self.core.state[0])
            if self.render_mode == "human":
                self.render()
        return (
            self.core.shared_obs[0],
            float(rew[0].sum()),
            bool(term[0]),
            bool(trunc[0]),
            self._info(),
        )

    def _info(self) -> dict[str, Any]:
        c = self.core
        col = c.collided[0].copy()
        return {
            "cost": 1.0 if col.any() else 0.0,
            "state": c.state[0].copy(),
            "goal_reached": c.goal_reached[0].copy(),
            "collided": col,
            "pair_collided": c.pair_collided[0].copy(),
            "out_of_domain": c.out_of_domain[0].copy(),
        }

    def render(self) -> NDArray[np.uint8] | None:
        """A frame (``rgb_array``) or a window update (``human``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render: called without a render_mode")
            return None
        return self.renderer.render(
            self.core.state[0], self.core.pair_collided[0], int(self.core.steps[0])
        )

    def close(self) -> None:
        """Close the render window, if any."""
        self._par.close()


def register_gymnasium() -> None:
    """Register every scenario (``rebar/<Name>-v0``) and ``rebar/Rebar-v0`` with Gymnasium."""
    registry = gymnasium.envs.registration.registry
    for name, eid in ENV_IDS.items():
        if eid not in registry:
            gymnasium.register(
                id=eid,
                entry_point="rebar_env.gym_view:RebarGymEnv",
                kwargs={"scenario": name},
            )
    if GENERIC_ID not in registry:
        gymnasium.register(id=GENERIC_ID, entry_point="rebar_env.gym_view:RebarGymEnv")


register_gymnasium()
