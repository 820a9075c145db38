"""Joint policies by name: the experts, a policy directory, and two learners that know nothing of
collisions, the test cases of a runtime shield.

A joint policy maps observations ``(B, N, D)`` to controls ``(B, N, 2)``. :func:`resolve_policy`
turns a spec into one: ``"expert"`` (the scenario's own), ``"expert:<name>"``, ``"random"``
(:class:`RandomPolicy`, uniform in U), ``"greedy"`` (:class:`GreedyPolicy`, straight to the goal,
blind to the other agents) or a policy directory (:func:`training.policies.load_policy_set`).
A policy with a ``reset(seed)`` method is reseeded by the episode runner at every episode
(:func:`training.episodes.run_episodes`), so two runs with the same seed see the same proposals.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rebar_env.scenarios import Scenario
from training.datasets import Policy, get_expert
from training.policies import load_policy_set

__all__ = ["LEARNERS", "GreedyPolicy", "RandomPolicy", "resolve_policy"]

LEARNERS = ("random", "greedy")
"""The names of the built-in learners :func:`resolve_policy` knows."""


def _check_obs(obs: NDArray, n_agents: int) -> NDArray:
    obs = np.asarray(obs)
    if obs.ndim < 2 or obs.shape[-2] != n_agents:
        raise ValueError(
            f"obs: expected shape (B, {n_agents}, D) or ({n_agents}, D), got {obs.shape}"
        )
    return obs


class RandomPolicy:
    """A uniform-random joint policy: every agent's control uniform in its box U.

    :param scenario: the scenario (control limits).
    :param seed: seed of the generator; :meth:`reset` reseeds it.
    """

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        self.u_low = scenario.system.u_low.copy()
        self.u_high = scenario.system.u_high.copy()
        self.n_agents = scenario.n_agents
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        """Reseed the generator.

        :param seed: the new seed.
        """
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: NDArray) -> NDArray[np.float64]:
        """Controls ``(B, N, 2)`` for observations ``(B, N, D)`` (or ``(N, 2)`` for ``(N, D)``).

        :param obs: the observations (only their leading shape is used).
        """
        obs = _check_obs(obs, self.n_agents)
        return self.rng.uniform(self.u_low, self.u_high, size=(*obs.shape[:-1], 2))


class GreedyPolicy:
    """Every agent steers straight to its goal, blind to the others: its next velocity
    ``v' = A_v x + B_v u + c_v`` is aimed at the goal at 90 % of the speed limit (slowing down
    within two steps of it), from its own measured state.

    :param scenario: the scenario (dynamics, limits, goals).
    """

    def __init__(self, scenario: Scenario) -> None:
        system = scenario.system
        self.system = system
        self.n_agents = system.n_agents
        vel = slice(2, 4)
        self._vel = vel
        self._pinv = np.linalg.pinv(system.B[:, vel, :])  # (N, 2, 2)
        bounds = np.stack([system.x_low[:, vel], system.x_high[:, vel]])
        self._vmax = 0.9 * np.min(np.abs(bounds), axis=0)
        self._goals = np.asarray(scenario.goals, dtype=np.float64)

    def __call__(self, obs: NDArray) -> NDArray[np.float64]:
        """Controls ``(B, N, 2)`` for observations ``(B, N, D)`` (or ``(N, 2)`` for ``(N, D)``)."""
        obs = _check_obs(obs, self.n_agents)
        single = obs.ndim == 2
        y = np.asarray(obs, dtype=np.float64).reshape(-1, self.n_agents, self.n_agents, 4)
        idx = np.arange(self.n_agents)
        x = y[:, idx, idx]  # agent i's own state, from its own observation: (B, N, 4)
        sys_ = self.system
        to_goal = self._goals - x[..., :2]
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        speed = np.minimum(self._vmax, 0.5 * dist)
        v_des = to_goal / np.maximum(dist, 1e-9) * speed
        free = np.einsum("nij,bnj->bni", sys_.A[:, self._vel, :], x) + sys_.c[:, self._vel]
        u = sys_.clip_control(np.einsum("nij,bnj->bni", self._pinv, v_des - free))
        return u[0] if single else u


def resolve_policy(
    spec: str | os.PathLike, scenario: Scenario, seed: int | None = None
) -> tuple[Policy, str]:
    """A joint policy from a spec: ``"expert"``, ``"expert:<name>"``, ``"random"``, ``"greedy"``
    or a policy directory.

    :param spec: the spec.
    :param scenario: the scenario (sizes, limits, goals, the default expert).
    :param seed: the seed of a random policy.
    :return: the callable ``(B, N, D) -> (B, N, 2)`` and a description.
    :raises ValueError: unknown expert or bad policy files.
    :raises FileNotFoundError: no such directory.
    """
    text = str(spec)
    if text == "random":
        return RandomPolicy(scenario, seed), "random"
    if text == "greedy":
        return GreedyPolicy(scenario), "greedy"
    if text == "expert":
        return get_expert(scenario.expert, scenario), f"expert:{scenario.expert}"
    if text.startswith("expert:"):
        name = text.split(":", 1)[1]
        return get_expert(name, scenario), f"expert:{name}"
    return load_policy_set(Path(text), scenario.system), str(Path(text))
