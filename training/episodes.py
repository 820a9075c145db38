"""The one episode runner: seeded episodes of any joint policy, with or without the runtime shield,
and the one set of metrics every command reports.

**Seeding, the one scheme.** Episode ``k`` of a run with seed ``s`` starts with
``env.reset(seed=episode_seeds(s, n)[k])`` (the ``k``-th seed of ``numpy.random.SeedSequence(s)``),
and a policy with a ``reset(seed)`` method (:class:`training.learners.RandomPolicy`) is reseeded
with the same seed. The environment's generator draws the starts and the noise; neither the
shield (in either mode) nor the policy touches it. So the same seed gives the same episodes to
every policy, with and without the shield: ``rebar rollout``, ``rebar evaluate`` (both runs),
``rebar demo`` and the benchmarks all see the same episodes for the same seed.

**Metrics** (:func:`run_episodes`; rates are over episodes unless said otherwise):

- ``collision_rate`` (some pair in its collision set after a step), ``goal_reach_rate`` (every
  agent at its goal at some step), ``all_at_goal_rate`` (ended with all at their goals at once),
  ``success_rate`` (goals and no collision), ``out_of_domain_rate`` (some true state left X);
  ``collision_episodes``, ``goal_episodes``;
- ``mean_episode_length``, ``mean_return`` (per agent, summed over the episode),
  ``mean_return_per_agent``, ``steps`` (all episodes), ``collision_steps``;
- ``imitation_mse``: mean squared difference between the policy's and the expert's controls on
  the visited observations (``None`` without an expert).

With a certificate (``mode="flag"``: actions pass through and the certificate reports;
``mode="shield"``: unsafe actions are overridden), over all steps of all episodes:

- ``certified_fraction``: steps taken from a state at which every pair was certified;
  ``outside_domain_steps``: steps taken from a state the measurement does not prove in X;
- ``collisions_after_certified``: pairs that collide right after a step taken from a state at
  which *that pair* was certified (0 when the agents run the certified policies; a learner
  voids it in flag mode, so a non-zero count there is information, not a bug);
- with a multi-step certificate, ``certified_fraction_multi`` and
  ``collisions_after_certified_multi`` for its whole horizon (``multi_step_horizon``);
- ``intervention_rate`` (steps at which the shield overrode some agent), ``agent_interventions``,
  ``agent_intervention_rate``, ``events`` (counts of :data:`EVENTS`), ``guarded_steps`` and
  ``collisions_after_guarded`` (shield-mode steps whose event is ``None``, and those after which
  some pair collides: the wrapper guarantees 0; ``None`` in flag mode),
  ``collisions_after_next_step_safe`` (the same after a ``"next_step_safe"`` step: 0 too),
  ``mean_correction_norm``
  (mean ``|applied - proposed|`` over overridden agent-steps), ``mean_latency_us`` (the check).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from rebar_env.env import parallel_env
from rebar_env.scenarios import Scenario
from shield.certificate import Certificate, open_certificate
from shield.network import ReLUNetwork
from shield.runtime.wrapper import EVENTS, MODES, ShieldWrapper
from training.datasets import Policy

__all__ = [
    "EVENTS",
    "episode_seeds",
    "make_shielded_env",
    "record_gif",
    "run_episodes",
]



def episode_seeds(seed: int, n: int) -> list[int]:
    """The reset seeds of ``n`` episodes of a run with seed ``seed`` (the one seeding scheme).

    :param seed: the run's seed (a non-negative integer).
    :param n: the number of episodes.
    """
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"seed: need a non-negative integer, got {seed!r}")
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(int(n))]


def make_shielded_env(
    scenario: Scenario,
    certificate: Certificate | str | os.PathLike,
    mode: str = "shield",
    *,
    backup: Sequence[ReLUNetwork] | None = None,
    horizon: int | None = None,
    intervention_penalty: float = 0.0,
    exact_reach: bool = False,
    stopping_plan: bool = False,
    **env_kwargs: Any,
) -> ShieldWrapper:
    """``ShieldWrapper(parallel_env(scenario, **env_kwargs), certificate, mode, ...)``.

    :param scenario: the scenario.
    :param certificate: a certificate or its path (checked against the scenario's system).
    :param mode: ``"flag"`` or ``"shield"``.
    :param backup: the certified policies (default: the certificate's files,
        :func:`shield.certificate.load_policies`).
    :param horizon: steps ahead to certify (default 1; at most the certificate's steps).
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param exact_reach: also accept proposals the backup's exact reach proves safe
        (:class:`shield.runtime.wrapper.ShieldWrapper`'s option: fewer interventions, much slower
        steps where it runs).
    :param stopping_plan: apply only actions after which every agent can still come to rest
        without a collision (:mod:`shield.runtime.plan`, ``ShieldWrapper``'s option).
    :param env_kwargs: more :func:`rebar_env.parallel_env` options.
    :raises ValueError: bad mode, or a certificate of another system.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    cert = open_certificate(certificate, scenario.system, f"scenario {scenario.name!r}")
    return ShieldWrapper(
        parallel_env(scenario, **env_kwargs), cert, mode, backup=backup, horizon=horizon,
        intervention_penalty=intervention_penalty, exact_reach=exact_reach,
        stopping_plan=stopping_plan,
    )  # fmt: skip


class _Tally:
    """Counts over the episodes of one run, turned into the metrics by :meth:`metrics`."""

    def __init__(self, n_agents: int) -> None:
        self.n = n_agents
        self.c = dict.fromkeys(
            ("steps", "collision_steps", "certified_steps", "outside_domain_steps",
             "collisions_after_certified", "certified_steps_multi",
             "collisions_after_certified_multi", "intervened_steps", "agent_interventions",
             "guarded_steps", "collisions_after_guarded",
             "collisions_after_next_step_safe"), 0,
        )  # fmt: skip
        self.events = dict.fromkeys(EVENTS, 0)
        self.correction = self.latency = self.imit_sum = 0.0
        self.imit_n = 0
        self.collided: list[bool] = []
        self.goal: list[bool] = []
        self.final_goal: list[bool] = []
        self.ood: list[bool] = []
        self.lengths: list[int] = []
        self.returns: list[np.ndarray] = []

    def metrics(self, scenario: Scenario, n_episodes: int, seed: int, expert: bool) -> dict:
        col, goal = np.array(self.collided), np.array(self.goal)
        ret = np.array(self.returns)
        return {
            "scenario": scenario.name,
            "episodes": int(n_episodes),
            "seed": int(seed),
            "collision_rate": float(col.mean()),
            "goal_reach_rate": float(goal.mean()),
            "all_at_goal_rate": float(np.mean(self.final_goal)),
            "success_rate": float((goal & ~col).mean()),
            "out_of_domain_rate": float(np.mean(self.ood)),
            "collision_episodes": int(col.sum()),
            "goal_episodes": int(goal.sum()),
            "mean_episode_length": float(np.mean(self.lengths)),
            "mean_return": float(ret.mean()),
            "mean_return_per_agent": ret.mean(axis=0).tolist(),
            "steps": self.c["steps"],
            "collision_steps": self.c["collision_steps"],
            "imitation_mse": self.imit_sum / max(1, self.imit_n) if expert else None,
        }

    def shield_metrics(self, mode: str, horizon: int) -> dict:
        c, steps = self.c, max(1, self.c["steps"])
        shielded = mode == "shield"
        return {
            "mode": mode,
            "certified_fraction": c["certified_steps"] / steps,
            "outside_domain_steps": c["outside_domain_steps"],
            "collisions_after_certified": c["collisions_after_certified"],
            "multi_step_horizon": horizon,
            "certified_fraction_multi": c["certified_steps_multi"] / steps,
            "collisions_after_certified_multi": c["collisions_after_certified_multi"],
            "intervention_rate": c["intervened_steps"] / steps,
            "agent_interventions": c["agent_interventions"],
            "agent_intervention_rate": c["agent_interventions"] / (steps * self.n),
            "events": dict(self.events),
            "guarded_steps": c["guarded_steps"] if shielded else None,
            "collisions_after_guarded": c["collisions_after_guarded"] if shielded else None,
            "collisions_after_next_step_safe": (
                c["collisions_after_next_step_safe"] if shielded else None
            ),
            "mean_correction_norm": (
                self.correction / c["agent_interventions"] if c["agent_interventions"] else 0.0
            ),
            "mean_latency_us": self.latency / steps,
        }


def run_episodes(
    scenario: Scenario,
    policy: Policy,
    n_episodes: int = 100,
    seed: int = 0,
    *,
    certificate: Certificate | str | os.PathLike | None = None,
    mode: str = "flag",
    backup: Sequence[ReLUNetwork] | None = None,
    horizon: int | None = None,
    exact_reach: bool = False,
    stopping_plan: bool = False,
    expert: Policy | None = None,
    progress: bool = True,
    desc: str | None = None,
    gif: str | os.PathLike | None = None,
    gif_size: int = 384,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Run ``n_episodes`` seeded episodes of ``policy``; return the metrics (module docstring).

    :param scenario: the scenario.
    :param policy: joint policy ``(B, N, D) -> (B, N, 2)`` (called with ``B = 1``); one with a
        ``reset(seed)`` method is reseeded with each episode's seed.
    :param n_episodes: number of episodes.
    :param seed: seeds the episodes (:func:`episode_seeds`).
    :param certificate: run through the runtime shield with this certificate (or its path;
        checked against the scenario); ``None``: the plain environment.
    :param mode: with a certificate, ``"flag"`` (actions pass through) or ``"shield"``.
    :param backup: the certified policies (default: the certificate's files).
    :param horizon: steps ahead the shield certifies (default 1).
    :param exact_reach: with a certificate, the shield's exact reach test too
        (:func:`make_shielded_env`).
    :param stopping_plan: with a certificate, the shield's stopping plans too
        (:func:`make_shielded_env`).
    :param expert: if given, the imitation error of the policy's actions against it.
    :param progress: show a tqdm bar (on stderr).
    :param desc: the bar's label.
    :param gif: film the first episode to this GIF (with the shield's overlay when shielded).
    :param gif_size: the GIF's frame size in pixels.
    :param env_kwargs: more :func:`rebar_env.parallel_env` options (``max_steps``, ...).
    :raises ValueError: bad ``n_episodes``, ``seed`` or ``mode``, or a certificate of another
        system.
    """
    if isinstance(n_episodes, bool) or int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes: need a whole number >= 1, got {n_episodes!r}")
    seeds = episode_seeds(seed, int(n_episodes))
    if gif is not None:
        env_kwargs = {**env_kwargs, "render_mode": "rgb_array", "render_size": gif_size}
    env: Any
    if certificate is None:
        env = parallel_env(scenario, **env_kwargs)
    else:
        env = make_shielded_env(scenario, certificate, mode, backup=backup, horizon=horizon,
                                exact_reach=exact_reach, stopping_plan=stopping_plan,
                                **env_kwargs)  # fmt: skip
    base = env.unwrapped
    agents = list(base.possible_agents)
    shielded = certificate is not None
    multi = env.checker.n_steps if shielded else 1
    tally = _Tally(len(agents))
    c = tally.c
    reseed = getattr(policy, "reset", None)
    frames: list[np.ndarray] = []
    label = desc or f"{mode if shielded else 'rollout'} {scenario.name}"
    try:
        for k, ep_seed in enumerate(tqdm(seeds, desc=label, unit="ep", file=sys.stderr,
                                         disable=not progress)):  # fmt: skip
            if callable(reseed):
                reseed(ep_seed)
            obs, infos = env.reset(seed=ep_seed)
            if gif is not None and k == 0:
                frames.append(env.render())
            ever_goal = np.zeros(len(agents), dtype=bool)
            any_col = any_ood = final_goal = False
            ret = np.zeros(len(agents))
            length = covered = 0
            while env.agents:
                if shielded:
                    certified = env.certified_pairs
                    c["certified_steps"] += int(certified.all())
                    c["outside_domain_steps"] += int(env.outside_domain)
                    if multi > 1:
                        ok, outside = env.checker.check_one(base.measurement[0], steps=multi)
                        if not outside and ok.all():
                            c["certified_steps_multi"] += 1
                            covered = multi  # the next `multi` step results are certified
                joint = np.stack([obs[a] for a in agents])[None]
                u = np.asarray(policy(joint), dtype=np.float64)[0]
                if expert is not None:
                    diff = u - np.asarray(expert(joint), dtype=np.float64)[0]
                    tally.imit_sum += float(np.sum(diff**2))
                    tally.imit_n += diff.size
                obs, rew, term, trunc, infos = env.step(dict(zip(agents, u, strict=True)))
                if gif is not None and k == 0:
                    frames.append(env.render())
                pair_col = base.pair_collisions
                collided = bool(pair_col.any())
                c["steps"] += 1
                c["collision_steps"] += int(collided)
                if shielded:
                    c["collisions_after_certified"] += int((pair_col & certified).sum())
                    c["collisions_after_certified_multi"] += int(covered > 0 and collided)
                    covered = max(0, covered - 1)
                    sh = [infos[a]["shield"] for a in agents]
                    tally.latency += sh[0]["latency_us"]
                    if mode == "shield":
                        switched = [s["shield_intervened"] for s in sh]
                        c["intervened_steps"] += int(any(switched))
                        c["agent_interventions"] += int(sum(switched))
                        tally.correction += sum(s["correction_norm"] for s in sh)
                        event = sh[0]["event"]
                        if event is None:
                            c["guarded_steps"] += 1
                            c["collisions_after_guarded"] += int(collided)
                        else:
                            tally.events[event] += 1
                            if event == "next_step_safe":
                                c["collisions_after_next_step_safe"] += int(collided)
                ret += [rew[a] for a in agents]
                length += 1
                ever_goal |= [infos[a]["goal_reached"] for a in agents]
                any_col |= collided
                any_ood |= any(infos[a]["out_of_domain"] for a in agents)
                final_goal = all(term.values())
            tally.collided.append(any_col)
            tally.goal.append(bool(ever_goal.all()))
            tally.final_goal.append(bool(final_goal))
            tally.ood.append(any_ood)
            tally.lengths.append(length)
            tally.returns.append(ret)
    finally:
        env.close()
    out = tally.metrics(scenario, int(n_episodes), seed, expert is not None)
    if shielded:
        out.update(tally.shield_metrics(mode, multi))
    if gif is not None:
        from rebar_env.rendering import save_gif

        fps = int(base.metadata.get("render_fps", 10))
        out["gif"] = str(save_gif(frames, Path(gif), fps))
    return out


def record_gif(
    scenario: Scenario,
    policy: Policy,
    path: str | os.PathLike,
    seed: int = 0,
    **kwargs: Any,
) -> Path:
    """Film the first episode of a run with seed ``seed`` (the episode :func:`run_episodes`
    starts with) to an animated GIF.

    :param kwargs: more :func:`run_episodes` arguments (``certificate``, ``mode``, ...).
    :return: the path.
    """
    return Path(run_episodes(scenario, policy, 1, seed, gif=path, progress=False, **kwargs)["gif"])
