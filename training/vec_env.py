"""An SB3 ``VecEnv`` over :class:`rebar_env.core.BatchedCore`: one slot per (env, agent).

``B`` environments of ``N`` agents give ``num_envs = B * N`` slots, slot ``e * N + i`` being agent
``i`` of environment ``e``; one SB3 policy acts for every slot (parameter sharing). Each slot
observes agent ``i``'s measured joint state through its ego-centric view
(:func:`training.policies.ego_transform`, an affine map, so an exported actor folds it into its
first layer and stays a plain ReLU network of the joint state); ``ego=False`` gives the raw joint
state instead (then agents sharing one measurement are indistinguishable).

Per-agent rewards; an environment's slots are done together with
``done = terminated or truncated``; ``infos[s]["TimeLimit.truncated"]`` is ``truncated and not
terminated`` and ``infos[s]["terminal_observation"]`` is the slot's last observation before the
automatic reset (SuperSuit's ``pettingzoo_env_to_vec_env_v1`` gets these wrong). Seeding with
:meth:`seed` takes effect at the next :meth:`reset`, as in SB3.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from rebar_env.core import BatchedCore
from rebar_env.scenarios import Scenario
from training.policies import ego_transform

__all__ = ["RebarVecEnv", "make_vec_env"]


def slot_actions(actions: np.ndarray, n_envs: int, n_agents: int) -> NDArray[np.float64]:
    """SB3's ``(B * N, 2)`` slot actions as ``(B, N, 2)``; ``ValueError`` on a wrong shape."""
    a = np.asarray(actions, dtype=np.float64)
    if a.shape != (n_envs * n_agents, 2):
        raise ValueError(f"actions: expected shape ({n_envs * n_agents}, 2), got {a.shape}")
    return a.reshape(n_envs, n_agents, 2)


class RebarVecEnv(VecEnv):
    """SB3 vectorised env: ``n_envs`` batched copies of ``scenario``, one slot per agent.

    :param scenario: the scenario.
    :param n_envs: number of environments ``B`` (slots: ``B * N``).
    :param seed: seed of the first reset (later ones continue the same generator).
    :param ego: observe the ego-centric view (default) or the raw joint state.
    :param core_kwargs: passed to :class:`BatchedCore` (``max_steps``, ``rewards``,
        ``terminate_on_collision``).
    :raises ValueError: agents with different control limits (parameter sharing needs one
        action space).
    """

    render_mode = None

    def __init__(
        self,
        scenario: Scenario,
        n_envs: int = 8,
        seed: int | None = None,
        ego: bool = True,
        **core_kwargs: Any,
    ) -> None:
        sys_ = scenario.system
        if not (np.all(sys_.u_low == sys_.u_low[0]) and np.all(sys_.u_high == sys_.u_high[0])):
            raise ValueError(
                f"scenario {scenario.name!r}: parameter sharing needs the same control limits "
                "for every agent"
            )
        self.scenario = scenario
        self.core = BatchedCore(scenario, n_envs, rng=seed, **core_kwargs)
        self.n_agents = scenario.n_agents
        self.n_envs = int(n_envs)
        self.ego = bool(ego)
        d = sys_.joint_state_dim
        if ego:
            maps = [ego_transform(scenario.goals, i) for i in range(self.n_agents)]
        else:
            maps = [(np.eye(d), np.zeros(d)) for _ in range(self.n_agents)]
        self._mt = np.stack([m.T for m, _ in maps]).astype(np.float32)  # (N, D, D)
        self._off = np.stack([o for _, o in maps]).astype(np.float32)  # (N, D)
        xlo, xhi = sys_.x_low.reshape(-1), sys_.x_high.reshape(-1)
        lows, highs = [], []
        for m, o in maps:  # interval image of X under each agent's map
            mp, mn = np.clip(m, 0, None), np.clip(m, None, 0)
            lows.append(mp @ xlo + mn @ xhi + o)
            highs.append(mp @ xhi + mn @ xlo + o)
        obs_space = gym.spaces.Box(
            np.min(lows, 0).astype(np.float32),
            np.max(highs, 0).astype(np.float32),
            dtype=np.float32,
        )
        act_space = gym.spaces.Box(
            sys_.u_low[0].astype(np.float32), sys_.u_high[0].astype(np.float32), dtype=np.float32
        )
        self._actions: NDArray[np.float64] | None = None
        self._obs: NDArray[np.float32] | None = None
        self._initial_seed = seed
        super().__init__(self.n_envs * self.n_agents, obs_space, act_space)

    # -- observations -------------------------------------------------------------------------
    def _views(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        """Core observations ``(B, N, D)`` -> slot observations ``(B * N, D)``."""
        z = np.einsum("bnd,nde->bne", obs, self._mt) + self._off
        return z.reshape(self.num_envs, -1).astype(np.float32)

    # -- VecEnv API ---------------------------------------------------------------------------
    def reset(self) -> NDArray[np.float32]:
        """Reset every environment (using the seed from :meth:`seed`, if one was set)."""
        seed = self._seeds[0]
        obs = self.core.reset(rng=seed)
        self._reset_seeds()
        self._reset_options()
        self._obs = self._views(obs)
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions ``(B * N, 2)`` for :meth:`step_wait`."""
        self._actions = slot_actions(actions, self.n_envs, self.n_agents)

    def step_wait(self) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], list]:
        """Step, auto-reset finished environments, return ``(obs, rewards, dones, infos)``."""
        if self._actions is None:
            raise RuntimeError("step_wait: call step_async first")
        obs, rew, term, trunc, info = self.core.step(self._actions)
        self._actions = None
        views = self._views(obs)
        done_env = term | trunc
        dones = np.repeat(done_env, self.n_agents)
        truncated = np.repeat(trunc & ~term, self.n_agents)
        collided = info["collided"].reshape(-1)
        goal = info["goal_reached"].reshape(-1)
        infos: list[dict[str, Any]] = [
            {"collided": bool(collided[s]), "goal_reached": bool(goal[s])}
            for s in range(self.num_envs)
        ]
        if done_env.any():
            for s in np.flatnonzero(dones):
                infos[s]["terminal_observation"] = views[s].copy()
                infos[s]["TimeLimit.truncated"] = bool(truncated[s])
            fresh = self.core.reset(mask=done_env)
            views = self._views(fresh)
        self._obs = views
        return views, rew.reshape(-1).astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """An attribute of this adapter (or of its core), once per selected slot."""
        target = self if hasattr(self, attr_name) else self.core
        return [getattr(target, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute of the shared core (all slots share it)."""
        setattr(self.core, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of the core once; its result is repeated per selected slot."""
        result = getattr(self.core, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        """No slot is a ``gym.Wrapper``: always ``False``."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """No rendering through the VecEnv (use the PettingZoo env)."""
        return [None for _ in range(self.num_envs)]


def make_vec_env(
    scenario: Scenario, n_envs: int = 8, seed: int | None = None, **kwargs: Any
) -> VecMonitor:
    """:class:`RebarVecEnv` wrapped in SB3's ``VecMonitor`` (episode returns and lengths).

    :param scenario: the scenario.
    :param n_envs: environments (slots: ``n_envs * N``).
    :param seed: seed of the first reset.
    :param kwargs: more :class:`RebarVecEnv` arguments.
    """
    return VecMonitor(RebarVecEnv(scenario, n_envs, seed=seed, **kwargs))
