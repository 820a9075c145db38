"""SB3 ``VecEnv`` adapters, one slot per (env, agent): over :class:`rebar_env.core.BatchedCore`
(:class:`RebarVecEnv`), and over shielded parallel envs (:class:`ShieldedVecEnv`).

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

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from rebar_env.core import BatchedCore
from rebar_env.scenarios import Scenario
from shield.certificate import Certificate, load_policies, open_certificate
from shield.network import ReLUNetwork
from training.episodes import make_shielded_env
from training.policies import ego_transform

__all__ = ["RebarVecEnv", "ShieldedVecEnv", "make_vec_env", "slot_actions", "slot_views"]


def slot_views(scenario: Scenario, ego: bool) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Each agent's view of the joint state, ``z_i = y @ mt[i] + off[i]``: the transposed maps
    ``mt`` ``(N, D, D)`` and offsets ``off`` ``(N, D)`` (ego-centric, or the identity)."""
    n, d = scenario.n_agents, scenario.system.joint_state_dim
    if ego:
        maps = [ego_transform(scenario.goals, i) for i in range(n)]
    else:
        maps = [(np.eye(d), np.zeros(d)) for _ in range(n)]
    mt = np.stack([m.T for m, _ in maps]).astype(np.float32)
    off = np.stack([o for _, o in maps]).astype(np.float32)
    return mt, off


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
        self._mt, self._off = slot_views(scenario, ego)  # (N, D, D), (N, D)
        xlo, xhi = sys_.x_low.reshape(-1), sys_.x_high.reshape(-1)
        lows, highs = [], []
        for mt, o in zip(self._mt.astype(np.float64), self._off, strict=True):
            m = mt.T  # interval image of X under each agent's map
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


class ShieldedVecEnv(VecEnv):
    """SB3 ``VecEnv`` over ``n_envs`` shielded parallel envs, one slot per (env, agent).

    Slot ``e * N + i`` is agent ``i`` of env ``e``, observing the same view as in
    :class:`RebarVecEnv` (ego-centric by default; the spaces are that class's, so a PPO model
    built on one accepts the other via ``set_env``). Each env is a
    :class:`~shield.runtime.wrapper.ShieldWrapper` around :func:`rebar_env.parallel_env`,
    stepped through the dict API.

    The actions SB3 passes in are the policy's **proposed** actions (SB3 keeps the sampled,
    unclipped action in its buffer; :mod:`training.rl` says why that is the right one for PPO).
    The wrapper may apply others; the reward includes ``-intervention_penalty`` on the
    agent-steps it overrode.

    ``infos[s]``: ``collided``, ``goal_reached``, ``shield`` (the agent's shield info), and in the
    first slot of each env ``shield_env`` (``intervened``: any agent overridden, ``agents``: how
    many, ``certified``: every pair certified before the action, ``event``, ``collided``,
    ``correction``: summed correction norm), which :class:`training.callbacks.
    ShieldStatsCallback` reads. An env's slots are done together (``terminated or truncated``);
    on done, ``terminal_observation``, ``TimeLimit.truncated`` (``truncated and not
    terminated``) and the wrapper's ``shield_episode`` totals are added and the env is reset.

    :param scenario: the scenario.
    :param certificate: a loaded certificate or its path (checked against the scenario).
    :param n_envs: number of environments ``B`` (slots: ``B * N``).
    :param seed: env ``e``'s first reset uses ``seed + e``; later resets continue its generator.
    :param ego: ego-centric views (default) or the raw joint state.
    :param mode: ``"shield"`` (default) or ``"flag"``.
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param horizon: steps ahead to certify.
    :param backup: the certified policies (default: the certificate's files,
        :func:`shield.certificate.load_policies`).
    :param env_kwargs: more :func:`rebar_env.parallel_env` options (``max_steps``, ``rewards``,
        ``terminate_on_collision``).
    """

    render_mode = None

    def __init__(
        self,
        scenario: Scenario,
        certificate: Certificate | str | os.PathLike,
        n_envs: int = 8,
        seed: int | None = None,
        ego: bool = True,
        mode: str = "shield",
        intervention_penalty: float = 0.0,
        horizon: int | None = None,
        backup: Sequence[ReLUNetwork] | None = None,
        **env_kwargs: Any,
    ) -> None:
        template = RebarVecEnv(scenario, 1, ego=ego)  # the spaces (and the limits check)
        certificate = open_certificate(certificate, scenario.system, f"scenario {scenario.name!r}")
        backup = load_policies(certificate) if backup is None else backup
        self.scenario = scenario
        self.certificate = certificate
        self.mode = mode
        self.ego = bool(ego)
        self.n_envs = int(n_envs)
        self.n_agents = scenario.n_agents
        self.envs = [
            make_shielded_env(
                scenario,
                certificate,
                mode,
                backup=backup,
                horizon=horizon,
                intervention_penalty=intervention_penalty,
                **env_kwargs,
            )
            for _ in range(self.n_envs)
        ]
        self.agents = list(self.envs[0].possible_agents)
        self._mt, self._off = slot_views(scenario, ego)
        self._initial_seed = seed
        self._actions: NDArray[np.float64] | None = None
        self._certified = np.zeros(self.n_envs, dtype=bool)  # every pair, at the current state
        super().__init__(
            self.n_envs * self.n_agents, template.observation_space, template.action_space
        )

    def _views(self, joint: NDArray[np.float32]) -> NDArray[np.float32]:
        """One env's observations ``(N, D)`` -> its slots' views ``(N, D)``."""
        return (np.einsum("nd,nde->ne", joint, self._mt) + self._off).astype(np.float32)

    def _joint(self, obs: dict) -> NDArray[np.float32]:
        return np.stack([obs[a] for a in self.agents]).astype(np.float32)

    def reset(self) -> NDArray[np.float32]:
        """Reset every env (seeds from :meth:`seed`, else the constructor's on the first reset)."""
        seeds = list(self._seeds)
        if all(s is None for s in seeds) and self._initial_seed is not None:
            seeds = [self._initial_seed + e for e in range(self.n_envs)]
            self._initial_seed = None
        out = np.empty((self.num_envs, self.observation_space.shape[0]), dtype=np.float32)
        n = self.n_agents
        for e, env in enumerate(self.envs):
            s = seeds[e] if e < len(seeds) else None
            obs, info = env.reset(seed=None if s is None else int(s))
            self._certified[e] = all(info[a]["shield"]["certified"] for a in self.agents)
            out[e * n : (e + 1) * n] = self._views(self._joint(obs))
        self._reset_seeds()
        self._reset_options()
        return out

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed env ``e`` with ``seed + e`` at the next :meth:`reset` (SB3's convention)."""
        if seed is None:
            seed = int(np.random.randint(0, 2**31 - 1))
        self._seeds = [seed + e for e in range(self.n_envs)]
        return self._seeds

    def step_async(self, actions: np.ndarray) -> None:
        """Store the proposed actions ``(B * N, 2)`` for :meth:`step_wait`."""
        self._actions = slot_actions(actions, self.n_envs, self.n_agents)

    def step_wait(self) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], list]:
        """Step every env through its shield, auto-reset finished ones."""
        if self._actions is None:
            raise RuntimeError("step_wait: call step_async first")
        n, agents = self.n_agents, self.agents
        obs_out = np.empty((self.num_envs, self.observation_space.shape[0]), dtype=np.float32)
        rew_out = np.empty(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = []
        for e, env in enumerate(self.envs):
            certified_before = bool(self._certified[e])
            obs, rew, term, trunc, info = env.step(
                {a: self._actions[e, k] for k, a in enumerate(agents)}
            )
            views = self._views(self._joint(obs))
            sl = slice(e * n, (e + 1) * n)
            rew_out[sl] = [rew[a] for a in agents]
            shield = [info[a]["shield"] for a in agents]
            slot_infos = [
                {
                    "collided": bool(info[a]["collided"]),
                    "goal_reached": bool(info[a]["goal_reached"]),
                    "shield": shield[k],
                }
                for k, a in enumerate(agents)
            ]
            intervened = [bool(s.get("shield_intervened", False)) for s in shield]
            slot_infos[0]["shield_env"] = {
                "intervened": any(intervened),
                "agents": int(sum(intervened)),
                "certified": certified_before,
                "event": shield[0].get("event"),
                "collided": any(info[a]["collided"] for a in agents),
                "correction": float(sum(s.get("correction_norm", 0.0) for s in shield)),
            }
            t, tr = all(term.values()), all(trunc.values())
            if t or tr:
                dones[sl] = True
                for k, a in enumerate(agents):
                    slot_infos[k]["terminal_observation"] = views[k].copy()
                    slot_infos[k]["TimeLimit.truncated"] = bool(tr and not t)
                    slot_infos[k]["shield_episode"] = dict(info[a].get("shield_episode", {}))
                obs, info = env.reset()
                views = self._views(self._joint(obs))
            self._certified[e] = all(info[a]["shield"]["certified"] for a in agents)
            obs_out[sl] = views
            infos.extend(slot_infos)
        self._actions = None
        return obs_out, rew_out, dones, infos

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """An attribute of this adapter (or of the slot's shielded env), per selected slot."""
        idx = self._get_indices(indices)
        if hasattr(self, attr_name):
            return [getattr(self, attr_name) for _ in idx]
        return [getattr(self.envs[i // self.n_agents], attr_name) for i in idx]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute of the selected slots' shielded envs."""
        for e in sorted({i // self.n_agents for i in self._get_indices(indices)}):
            setattr(self.envs[e], attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of each selected slot's shielded env (once per env, repeated per slot)."""
        idx = self._get_indices(indices)
        results = {
            e: getattr(self.envs[e], method_name)(*method_args, **method_kwargs)
            for e in sorted({i // self.n_agents for i in idx})
        }
        return [results[i // self.n_agents] for i in idx]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        """No slot is a ``gym.Wrapper``: always ``False``."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """No rendering through the VecEnv (render a :class:`ShieldWrapper` directly)."""
        return [None for _ in range(self.num_envs)]
