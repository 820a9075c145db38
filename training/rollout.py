"""Rollouts and evaluation of any joint policy (expert, BC or PPO policy directory).

:func:`evaluate` runs ``K`` episodes through one :class:`rebar_env.core.BatchedCore` (all episodes
stepped together, finished ones masked), so a seed fixes the starts *and* the noise sequence: two
policies evaluated with the same seed face the same episodes. Metrics:

- ``collision_rate``: episodes with a collision (some pair in its collision set after a step);
- ``goal_reach_rate``: episodes in which every agent was at its goal at some step;
- ``all_at_goal_rate``: episodes that ended with all agents at their goals at once (terminated);
- ``success_rate``: goal reached by every agent and no collision;
- ``out_of_domain_rate``: episodes in which some true state left X;
- ``mean_episode_length``, ``mean_return`` (per agent, summed over the episode);
- ``imitation_mse``: mean squared difference between the policy's and the expert's controls on
  the visited observations (averaged over steps, agents and the two components).

:func:`record_gif` renders one episode through the PettingZoo env (``render_mode="rgb_array"``).

:func:`resolve_policy` also knows ``"random"``: a :class:`RandomPolicy`, uniform in U (a learner
that knows nothing, the test case of a runtime shield).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from rebar_env.scenarios import Scenario
from training.datasets import Policy, get_expert
from training.policies import load_policy_set

__all__ = ["RandomPolicy", "evaluate", "record_gif", "resolve_policy"]


class RandomPolicy:
    """A uniform-random joint policy: every agent's control uniform in its box U.

    :param scenario: the scenario (control limits).
    :param seed: seed of the generator; :meth:`reset` reseeds it (shielded rollouts call it with
        each episode's seed so two runs see the same proposals).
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
        obs = np.asarray(obs)
        if obs.ndim < 2 or obs.shape[-2] != self.n_agents:
            raise ValueError(
                f"obs: expected shape (B, {self.n_agents}, D) or ({self.n_agents}, D), "
                f"got {obs.shape}"
            )
        return self.rng.uniform(self.u_low, self.u_high, size=(*obs.shape[:-1], 2))


def resolve_policy(
    spec: str | os.PathLike, scenario: Scenario, seed: int | None = None
) -> tuple[Policy, str]:
    """A joint policy from a spec: ``"expert"``, ``"expert:<name>"``, ``"random"`` or a directory.

    :param spec: the spec (``"random"``: a :class:`RandomPolicy` seeded with ``seed``).
    :param scenario: the scenario (sizes, limits, the default expert).
    :param seed: the seed of a random policy.
    :return: the callable ``(B, N, D) -> (B, N, 2)`` and a description.
    :raises ValueError: unknown expert or bad policy files.
    :raises FileNotFoundError: no such directory.
    """
    text = str(spec)
    if text == "random":
        return RandomPolicy(scenario, seed), "random"
    if text == "expert":
        return get_expert(scenario.expert, scenario), f"expert:{scenario.expert}"
    if text.startswith("expert:"):
        name = text.split(":", 1)[1]
        return get_expert(name, scenario), f"expert:{name}"
    return load_policy_set(Path(text), scenario.system), str(Path(text))


def evaluate(
    scenario: Scenario,
    policy: Policy,
    n_episodes: int = 100,
    seed: int = 0,
    *,
    expert: Policy | None = None,
    batch_size: int = 1000,
    progress: bool = True,
    **core_kwargs: Any,
) -> dict[str, Any]:
    """Run ``n_episodes`` episodes of ``policy`` and return the metrics (module docstring).

    :param scenario: the scenario.
    :param policy: joint policy ``(B, N, D) -> (B, N, 2)``.
    :param n_episodes: number of episodes K.
    :param seed: seeds starts and noise (same seed: same episodes for every policy).
    :param expert: if given, the imitation error against it is measured.
    :param batch_size: episodes stepped together.
    :param progress: show a tqdm bar.
    :param core_kwargs: passed to :class:`BatchedCore` (``max_steps``, ...).
    """
    from rebar_env.core import BatchedCore

    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes: need a whole number >= 1, got {n_episodes!r}")
    total = int(n_episodes)
    rng = np.random.default_rng(seed)
    collided, goal_all, at_goal, ood = [], [], [], []
    lengths, returns = [], []
    imit_sum, imit_n = 0.0, 0
    with tqdm(
        total=total, desc=f"evaluate {scenario.name}", unit="ep", disable=not progress
    ) as bar:
        done_eps = 0
        while done_eps < total:
            b = min(batch_size, total - done_eps)
            core = BatchedCore(scenario, b, rng=int(rng.integers(2**63)), **core_kwargs)
            obs = core.reset()
            alive = np.ones(b, dtype=bool)
            ever_goal = np.zeros((b, scenario.n_agents), dtype=bool)
            any_col = np.zeros(b, dtype=bool)
            any_ood = np.zeros(b, dtype=bool)
            length = np.zeros(b, dtype=np.int64)
            ret = np.zeros((b, scenario.n_agents))
            final_goal = np.zeros(b, dtype=bool)
            for _ in range(core.max_steps):
                u = np.asarray(policy(obs), dtype=np.float64)
                if expert is not None and alive.any():
                    diff = u[alive] - np.asarray(expert(obs[alive]), dtype=np.float64)
                    imit_sum += float(np.sum(diff**2))
                    imit_n += diff.size
                obs, rew, term, trunc, info = core.step(u)
                ret[alive] += rew[alive]
                length[alive] += 1
                ever_goal[alive] |= info["goal_reached"][alive]
                any_col[alive] |= info["pair_collided"][alive].any(axis=1)
                any_ood[alive] |= info["out_of_domain"][alive].any(axis=1)
                final_goal[alive] = term[alive]
                alive &= ~(term | trunc)
                if not alive.any():
                    break
            collided.append(any_col)
            goal_all.append(ever_goal.all(axis=1))
            at_goal.append(final_goal)
            ood.append(any_ood)
            lengths.append(length)
            returns.append(ret)
            done_eps += b
            bar.update(b)
    col = np.concatenate(collided)
    goal = np.concatenate(goal_all)
    ret_all = np.concatenate(returns)
    return {
        "scenario": scenario.name,
        "episodes": total,
        "seed": int(seed),
        "collision_rate": float(col.mean()),
        "goal_reach_rate": float(goal.mean()),
        "all_at_goal_rate": float(np.concatenate(at_goal).mean()),
        "success_rate": float((goal & ~col).mean()),
        "out_of_domain_rate": float(np.concatenate(ood).mean()),
        "mean_episode_length": float(np.concatenate(lengths).mean()),
        "mean_return": float(ret_all.mean()),
        "mean_return_per_agent": ret_all.mean(axis=0).tolist(),
        "imitation_mse": None if expert is None else imit_sum / max(1, imit_n),
    }


def record_gif(
    scenario: Scenario,
    policy: Policy,
    path: str | os.PathLike,
    seed: int = 0,
    fps: int | None = None,
    on_frame: Callable[[NDArray[np.uint8]], None] | None = None,
    wrap: Callable[[Any], Any] | None = None,
) -> Path:
    """Render one episode of ``policy`` to an animated GIF.

    :param scenario: the scenario.
    :param policy: joint policy ``(B, N, D) -> (B, N, 2)``.
    :param path: the ``.gif`` to write.
    :param seed: the episode's seed.
    :param fps: frames per second (default: the env's ``render_fps``).
    :param on_frame: optional callback per frame.
    :param wrap: optional ``env -> wrapped env`` (e.g. a :class:`shield.wrapper.ShieldWrapper`,
        whose frames show the RBPOAs).
    :return: the path.
    """
    from rebar_env.env import parallel_env
    from rebar_env.rendering import save_gif

    env = parallel_env(scenario, render_mode="rgb_array")
    if wrap is not None:
        env = wrap(env)
    try:
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        agents = list(env.possible_agents)
        while env.agents:
            joint = np.stack([obs[a] for a in agents])[None]
            u = np.asarray(policy(joint))[0]
            obs, *_ = env.step({a: u[i] for i, a in enumerate(agents)})
            frames.append(env.render())
        fps = fps or int(env.metadata.get("render_fps", 10))
    finally:
        env.close()
    if on_frame is not None:
        for f in frames:
            on_frame(f)
    return save_gif(frames, path, fps)
