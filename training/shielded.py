"""Shielded rollouts, shielded evaluation and PPO with the runtime shield in the loop.

Everything here runs episodes through :class:`shield.wrapper.ShieldWrapper` (the PettingZoo dict
API), so the figures are exactly what the wrapper guarantees and reports:

* :func:`shielded_rollouts` runs ``K`` seeded episodes of a joint policy in ``"flag"`` or
  ``"shield"`` mode and adds the shield's figures to the usual rollout metrics (see its
  docstring). Episode ``k`` is seeded with the ``k``-th seed of ``SeedSequence(seed)``, so two
  runs with the same ``seed`` start from the same states and draw the same measurement noise
  (the env's generator is not consumed by the wrapper or by the policy); a
  :class:`training.rollout.RandomPolicy` is reseeded per episode the same way.
* :func:`compare_shielded` evaluates one policy without the shield (``"flag"`` mode: the actions
  pass through untouched, the certificate only reports) and with it (``"shield"`` mode) on the
  same episodes; :func:`plot_comparison` draws the side-by-side bar plot.
* :class:`ShieldedVecEnv` is an SB3 ``VecEnv`` over ``B`` shielded parallel envs, one slot per
  (env, agent) with the same ego-centric observations and spaces as
  :class:`training.vec_env.RebarVecEnv`; :class:`ShieldStatsCallback` logs the shield's
  statistics under ``shield/...``; :func:`train_rl_shielded` trains PPO with both.

Which action goes into PPO's rollout buffer
-------------------------------------------
The **proposed** one: the action the policy sampled. PPO's loss uses the likelihood ratio
``pi_new(a | s) / pi_old(a | s)`` of the action ``a`` drawn from ``pi_old``; an action the shield
substituted was drawn from the backup policy, not from ``pi_old``, so storing it would make the
ratio (and GAE's on-policy assumption) wrong, and its log-probability under the Gaussian actor
can be arbitrarily small, which blows up the update. The shield is part of the environment: the
applied (overridden) action changes the next state and the reward (``intervention_penalty``),
and that is how the learner feels it. SB3 stores the sampled action by construction (the VecEnv
receives a clipped copy); this VecEnv does not change that. The applied action is available in
``infos[s]["shield"]["applied_action"]``.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from tqdm.auto import tqdm

from rebar_env.files import atomic_write
from rebar_env.scenarios import Scenario
from shield.certificate import Certificate, load_certificate
from shield.network import ReLUNetwork, load_network
from shield.wrapper import MODES, ShieldWrapper
from training.datasets import Policy
from training.policies import PolicySet, ego_transform

__all__ = [
    "EVENTS",
    "COMPARED",
    "ShieldStatsCallback",
    "ShieldedVecEnv",
    "compare_shielded",
    "comparison_rows",
    "load_backup",
    "make_shielded_env",
    "open_certificate",
    "plot_comparison",
    "shielded_rollouts",
    "train_rl_shielded",
]

EVENTS = ("no_certified_option", "outside_domain")
"""The values of ``info[agent]["shield"]["event"]`` other than ``None``."""

COMPARED = (
    ("collision_rate", "collision rate"),
    ("intervention_rate", "intervention rate"),
    ("certified_fraction", "certified steps"),
    ("goal_reach_rate", "goal reach"),
    ("mean_return", "return"),
)
"""The metrics :func:`compare_shielded` puts side by side: ``(key, label)``."""


# -- certificates -------------------------------------------------------------------------------
def open_certificate(path: str | os.PathLike, scenario: Scenario) -> Certificate:
    """Load a certificate and check it was verified for ``scenario``'s system.

    :param path: the certificate (JSON).
    :param scenario: the scenario it must certify.
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a valid certificate, or it certifies another system.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--shield: certificate file not found: {path}")
    cert = load_certificate(path)
    if cert.system != scenario.system:
        what = (
            "measurement model"
            if cert.system.measurement != scenario.system.measurement
            else "system (dynamics, limits, domain, noise or collision set)"
        )
        raise ValueError(
            f"--shield: certificate {path} was verified for a different {what} than scenario "
            f"{scenario.name!r} ({cert.system.n_agents} agents, system hash "
            f"{cert.system.content_hash()[:12]} vs {scenario.system.content_hash()[:12]}); "
            "verify the backup policies for this scenario"
        )
    return cert


def load_backup(cert: Certificate, cert_path: str | os.PathLike | None = None) -> list[ReLUNetwork]:
    """The certified backup policies, from the paths recorded in the certificate.

    A relative path that does not exist from the working directory is also tried relative to the
    certificate's folder. The hashes are checked by :class:`ShieldWrapper`.

    :param cert: the certificate.
    :param cert_path: where it was read from (for the fallback).
    :raises ValueError: a policy was verified from memory (no path recorded).
    :raises FileNotFoundError: a recorded policy file is gone.
    """
    nets = []
    for a, entry in enumerate(cert.data["policies"]):
        recorded = entry.get("path")
        if not recorded:
            raise ValueError(f"certificate: the policy of agent {a} has no recorded path")
        path = Path(recorded)
        if not path.is_file() and not path.is_absolute() and cert_path is not None:
            path = Path(cert_path).parent / recorded
        if not path.is_file():
            raise FileNotFoundError(
                f"certificate: the backup policy of agent {a} is missing: {recorded}"
            )
        nets.append(load_network(path, input_dim=cert.system.joint_state_dim))
    return nets



def resolve_certificate(
    certificate: Certificate | str | os.PathLike,
    scenario: Scenario,
    backup: Sequence[ReLUNetwork] | None = None,
) -> tuple[Certificate, Sequence[ReLUNetwork], str | os.PathLike | None]:
    """``(certificate, backup policies, certificate path or None)`` from a path or an object.

    :raises FileNotFoundError, ValueError: see :func:`open_certificate` and :func:`load_backup`.
    """
    cert_path = None
    if not isinstance(certificate, Certificate):
        cert_path = certificate
        certificate = open_certificate(certificate, scenario)
    if backup is None:
        backup = load_backup(certificate, cert_path)
    return certificate, backup, cert_path

def make_shielded_env(
    scenario: Scenario,
    certificate: Certificate | str | os.PathLike,
    mode: str = "shield",
    *,
    backup: Sequence[ReLUNetwork] | None = None,
    horizon: int | None = None,
    intervention_penalty: float = 0.0,
    **env_kwargs: Any,
) -> ShieldWrapper:
    """``ShieldWrapper(parallel_env(scenario, **env_kwargs), certificate, mode, ...)``.

    :param scenario: the scenario.
    :param certificate: a loaded certificate or its path.
    :param mode: ``"flag"`` or ``"shield"``.
    :param backup: the certified policies (default: loaded via :func:`load_backup`).
    :param horizon: steps ahead to certify (default: all the certificate's).
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param env_kwargs: more :func:`rebar_env.parallel_env` options.
    :raises ValueError: bad mode, or a certificate of another system.
    """
    from rebar_env.env import parallel_env

    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    certificate, backup, cert_path = resolve_certificate(certificate, scenario, backup)
    env = parallel_env(scenario, **env_kwargs)
    return ShieldWrapper(
        env,
        certificate,
        mode,
        backup=backup,
        horizon=horizon,
        intervention_penalty=intervention_penalty,
    )


def _episode_seeds(seed: int, n: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(n)]


def _certified_pairs(infos: dict, agents: Sequence[str], pairs: list[tuple[int, int]]) -> NDArray:
    """Per pair (in ``pairs`` order): certified at this state, from the agents' shield infos."""
    bad = set()
    for a in agents:
        bad.update(tuple(p) for p in infos[a]["shield"]["uncertified_pairs"])
        if infos[a]["shield"]["outside_domain"]:
            return np.zeros(len(pairs), dtype=bool)
    return np.array([p not in bad for p in pairs], dtype=bool)


# -- rollouts -----------------------------------------------------------------------------------
def shielded_rollouts(
    scenario: Scenario,
    policy: Policy,
    certificate: Certificate | str | os.PathLike,
    mode: str = "flag",
    n_episodes: int = 100,
    seed: int = 0,
    *,
    backup: Sequence[ReLUNetwork] | None = None,
    horizon: int | None = None,
    expert: Policy | None = None,
    progress: bool = True,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Run ``n_episodes`` seeded episodes of ``policy`` through the shield; return the metrics.

    The rollout metrics of :func:`training.rollout.evaluate` (``collision_rate``,
    ``goal_reach_rate``, ``all_at_goal_rate``, ``success_rate``, ``out_of_domain_rate``,
    ``mean_episode_length``, ``mean_return``, ``mean_return_per_agent``, ``imitation_mse`` of the
    *proposed* actions), plus, over all steps of all episodes:

    - ``steps``; ``certified_fraction``: steps taken from a state at which every pair was
      certified (the check before the action);
    - ``intervention_rate``: steps at which the shield overrode at least one agent;
      ``agent_interventions`` (agent-steps overridden) and ``agent_intervention_rate``;
    - ``events``: counts of ``"no_certified_option"`` and ``"outside_domain"``;
    - ``collision_steps``: steps after which some pair is in its collision set;
    - ``collisions_after_certified``: pairs that collide right after a step taken from a state at
      which *that pair* was certified. In flag mode this is 0 when the agents run the certified
      policies (the certificate's guarantee); a learner other than the certified policies voids
      it, so a non-zero count in flag mode with a learner is information, not a bug;
    - ``guarded_steps``, ``collisions_after_guarded``: shield-mode steps whose ``event`` is
      ``None`` and those of them after which some pair collides; the wrapper guarantees 0
      (measurement noise within ``eps``, true state in X). ``None`` in flag mode;
    - ``mean_correction_norm``: mean ``|applied - proposed|`` over overridden agent-steps;
    - ``mean_latency_us``: the online check's mean latency.

    :param scenario: the scenario.
    :param policy: joint policy ``(B, N, D) -> (B, N, 2)`` (called with ``B = 1``); one with a
        ``reset(seed)`` method (e.g. :class:`training.rollout.RandomPolicy`) is reseeded with
        each episode's seed.
    :param certificate: a loaded certificate or its path (checked against the scenario).
    :param mode: ``"flag"`` (actions pass through) or ``"shield"`` (unsafe ones overridden).
    :param n_episodes: number of episodes K.
    :param seed: seeds the episodes (same seed: same starts and noise for every policy and mode).
    :param backup: the certified policies (default: the certificate's files).
    :param horizon: steps ahead to certify (default: all the certificate's steps).
    :param expert: if given, the imitation error of the proposed actions against it.
    :param progress: show a tqdm bar.
    :param env_kwargs: more :func:`rebar_env.parallel_env` options (``max_steps``, ...).
    :raises ValueError: bad ``n_episodes`` or ``mode``, or a certificate of another system.
    """
    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes: need a whole number >= 1, got {n_episodes!r}")
    env = make_shielded_env(
        scenario, certificate, mode, backup=backup, horizon=horizon, **env_kwargs
    )
    base = env.unwrapped
    agents = list(base.possible_agents)
    n = len(agents)
    sys_pairs = list(base.system.pairs)
    order = np.array([sys_pairs.index(tuple(p)) for p in env.checker.pairs])
    cert_pairs = [tuple(p) for p in env.checker.pairs]
    reseed = getattr(policy, "reset", None)
    c = dict.fromkeys(
        (
            "steps",
            "certified_steps",
            "intervened_steps",
            "agent_interventions",
            "collision_steps",
            "collisions_after_certified",
            "guarded_steps",
            "collisions_after_guarded",
        ),
        0,
    )
    events = dict.fromkeys(EVENTS, 0)
    correction, latency = 0.0, 0.0
    imit_sum, imit_n = 0.0, 0
    collided, goal_all, at_goal, ood, lengths, returns = [], [], [], [], [], []
    seeds = _episode_seeds(seed, int(n_episodes))
    for ep_seed in tqdm(seeds, desc=f"{mode} {scenario.name}", unit="ep", disable=not progress):
        if callable(reseed):
            reseed(ep_seed)
        obs, infos = env.reset(seed=ep_seed)
        certified = _certified_pairs(infos, agents, cert_pairs)
        ever_goal = np.zeros(n, dtype=bool)
        any_col = any_ood = final_goal = False
        ret = np.zeros(n)
        length = 0
        while env.agents:
            joint = np.stack([obs[a] for a in agents])[None]
            u = np.asarray(policy(joint), dtype=np.float64)[0]
            if expert is not None:
                diff = u - np.asarray(expert(joint), dtype=np.float64)[0]
                imit_sum += float(np.sum(diff**2))
                imit_n += diff.size
            obs, rew, term, trunc, infos = env.step({a: u[k] for k, a in enumerate(agents)})
            pair_col = base.core.pair_collided[0][order]
            sh = [infos[a]["shield"] for a in agents]
            c["steps"] += 1
            c["certified_steps"] += int(certified.all())
            c["collision_steps"] += int(pair_col.any())
            c["collisions_after_certified"] += int((pair_col & certified).sum())
            latency += sh[0]["latency_us"]
            if mode == "shield":
                switched = np.array([s["shield_intervened"] for s in sh])
                c["intervened_steps"] += int(switched.any())
                c["agent_interventions"] += int(switched.sum())
                correction += sum(s["correction_norm"] for s in sh)
                event = sh[0]["event"]
                if event is None:
                    c["guarded_steps"] += 1
                    c["collisions_after_guarded"] += int(pair_col.any())
                else:
                    events[event] += 1
            certified = _certified_pairs(infos, agents, cert_pairs)
            ret += [rew[a] for a in agents]
            length += 1
            ever_goal |= [infos[a]["goal_reached"] for a in agents]
            any_col |= any(infos[a]["collided"] for a in agents)
            any_ood |= any(infos[a]["out_of_domain"] for a in agents)
            final_goal = all(term.values())
        collided.append(any_col)
        goal_all.append(bool(ever_goal.all()))
        at_goal.append(bool(final_goal))
        ood.append(any_ood)
        lengths.append(length)
        returns.append(ret)
    env.close()
    col, goal = np.array(collided), np.array(goal_all)
    ret_all = np.array(returns)
    steps = max(1, c["steps"])
    shield_mode = mode == "shield"
    return {
        "scenario": scenario.name,
        "mode": mode,
        "episodes": int(n_episodes),
        "seed": int(seed),
        "collision_rate": float(col.mean()),
        "goal_reach_rate": float(goal.mean()),
        "all_at_goal_rate": float(np.mean(at_goal)),
        "success_rate": float((goal & ~col).mean()),
        "out_of_domain_rate": float(np.mean(ood)),
        "mean_episode_length": float(np.mean(lengths)),
        "mean_return": float(ret_all.mean()),
        "mean_return_per_agent": ret_all.mean(axis=0).tolist(),
        "imitation_mse": None if expert is None else imit_sum / max(1, imit_n),
        "steps": c["steps"],
        "certified_fraction": c["certified_steps"] / steps,
        "intervention_rate": c["intervened_steps"] / steps,
        "agent_interventions": c["agent_interventions"],
        "agent_intervention_rate": c["agent_interventions"] / (steps * n),
        "events": events,
        "collision_steps": c["collision_steps"],
        "collisions_after_certified": c["collisions_after_certified"],
        "guarded_steps": c["guarded_steps"] if shield_mode else None,
        "collisions_after_guarded": c["collisions_after_guarded"] if shield_mode else None,
        "mean_correction_norm": (
            correction / c["agent_interventions"] if c["agent_interventions"] else 0.0
        ),
        "mean_latency_us": latency / steps,
    }


def compare_shielded(
    scenario: Scenario,
    policy: Policy,
    certificate: Certificate | str | os.PathLike,
    n_episodes: int = 100,
    seed: int = 0,
    **kwargs: Any,
) -> dict[str, Any]:
    """``policy`` without the shield (flag mode) and with it (shield mode), same episodes.

    :param scenario: the scenario.
    :param policy: the joint policy.
    :param certificate: a loaded certificate or its path.
    :param n_episodes: episodes per run.
    :param seed: seeds both runs identically.
    :param kwargs: more :func:`shielded_rollouts` arguments (``backup``, ``horizon``, ...).
    :return: ``{"unshielded": metrics, "shielded": metrics, ...}``.
    """
    certificate, kwargs["backup"], cert_path = resolve_certificate(
        certificate, scenario, kwargs.get("backup")
    )
    cert_path = None if cert_path is None else str(cert_path)
    runs = {
        name: shielded_rollouts(scenario, policy, certificate, mode, n_episodes, seed, **kwargs)
        for name, mode in (("unshielded", "flag"), ("shielded", "shield"))
    }
    return {
        "scenario": scenario.name,
        "certificate": cert_path,
        "certificate_verified_safe": certificate.verified_safe,
        "episodes": int(n_episodes),
        "seed": int(seed),
        **runs,
    }


def comparison_rows(result: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(label, without shield, with shield)`` rows of a :func:`compare_shielded` result."""
    rows = [(label, result["unshielded"][k], result["shielded"][k]) for k, label in COMPARED]
    rows.append(
        ("success", result["unshielded"]["success_rate"], result["shielded"]["success_rate"])
    )
    for key in ("agent_interventions", "collisions_after_guarded"):
        rows.append((key.replace("_", " "), result["unshielded"][key], result["shielded"][key]))
    for e in EVENTS:
        rows.append(
            (f"event {e}", result["unshielded"]["events"][e], result["shielded"]["events"][e])
        )
    return rows


def plot_comparison(result: dict[str, Any], path: str | os.PathLike) -> Path:
    """Bar plot of a :func:`compare_shielded` result: rates side by side, and the returns.

    :param result: the comparison.
    :param path: the ``.png`` to write (atomically).
    :return: the path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates = [(k, label) for k, label in COMPARED if k != "mean_return"]
    fig, (ax, ax_r) = plt.subplots(
        1, 2, figsize=(9, 3.6), gridspec_kw={"width_ratios": [len(rates), 1.2]}
    )
    x = np.arange(len(rates))
    w = 0.38
    colors = {"unshielded": "#9aa5b1", "shielded": "#2b7bba"}
    labels = {"unshielded": "without shield", "shielded": "with shield"}
    for off, name in ((-w / 2, "unshielded"), (w / 2, "shielded")):
        vals = [result[name][k] for k, _ in rates]
        bars = ax.bar(x + off, vals, w, label=labels[name], color=colors[name])
        ax.bar_label(bars, fmt="%.2f", fontsize=7, padding=1)
        r = result[name]["mean_return"]
        bar = ax_r.bar([off], [r], w, color=colors[name])
        ax_r.bar_label(bar, fmt="%.2f", fontsize=7, padding=1)
    ax.set_xticks(x, [label for _, label in rates])
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("rate")
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    ax_r.set_xticks([0], ["mean return"])
    ax_r.axhline(0, color="black", lw=0.6)
    fig.suptitle(
        f"{result['scenario']}: {result.get('policy', 'policy')}, "
        f"{result['episodes']} episodes (seed {result['seed']})",
        fontsize=10,
    )
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120), suffix=".png")
    finally:
        plt.close(fig)


# -- the VecEnv ---------------------------------------------------------------------------------
class ShieldedVecEnv(VecEnv):
    """SB3 ``VecEnv`` over ``n_envs`` shielded parallel envs, one slot per (env, agent).

    Slot ``e * N + i`` is agent ``i`` of env ``e``, observing the same view as in
    :class:`training.vec_env.RebarVecEnv` (ego-centric by default; the spaces are that class's,
    so a PPO model built on one accepts the other via ``set_env``). Each env is a
    :class:`ShieldWrapper` around :func:`rebar_env.parallel_env`, stepped through the dict API.

    The actions SB3 passes in are the policy's **proposed** actions (SB3 keeps the sampled,
    unclipped action in its buffer; see the module docstring for why that is the right one for
    PPO). The wrapper may apply others; the reward includes ``-intervention_penalty`` on the
    agent-steps it overrode.

    ``infos[s]``: ``collided``, ``goal_reached``, ``shield`` (the agent's shield info), and in the
    first slot of each env ``shield_env`` (``intervened``: any agent overridden, ``agents``: how
    many, ``certified``: every pair certified before the action, ``event``, ``collided``,
    ``correction``: summed correction norm), which :class:`ShieldStatsCallback` reads. An env's
    slots are done together (``terminated or truncated``); on done, ``terminal_observation``,
    ``TimeLimit.truncated`` (``truncated and not terminated``) and the wrapper's
    ``shield_episode`` totals are added and the env is reset.

    :param scenario: the scenario.
    :param certificate: a loaded certificate or its path (checked against the scenario).
    :param n_envs: number of environments ``B`` (slots: ``B * N``).
    :param seed: env ``e``'s first reset uses ``seed + e``; later resets continue its generator.
    :param ego: ego-centric views (default) or the raw joint state.
    :param mode: ``"shield"`` (default) or ``"flag"``.
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param horizon: steps ahead to certify.
    :param backup: the certified policies (default: the certificate's files).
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
        from training.vec_env import RebarVecEnv

        template = RebarVecEnv(scenario, 1, ego=ego)  # the spaces (and the limits check)
        certificate, backup, cert_path = resolve_certificate(certificate, scenario, backup)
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
        d = scenario.system.joint_state_dim
        if ego:
            maps = [ego_transform(scenario.goals, i) for i in range(self.n_agents)]
        else:
            maps = [(np.eye(d), np.zeros(d)) for _ in range(self.n_agents)]
        self._mt = np.stack([m.T for m, _ in maps]).astype(np.float32)
        self._off = np.stack([o for _, o in maps]).astype(np.float32)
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
        from training.vec_env import slot_actions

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


# -- the callback -------------------------------------------------------------------------------
class ShieldStatsCallback(BaseCallback):
    """Log the shield's statistics under ``shield/...`` once per PPO rollout.

    Reads the ``shield_env`` entries that :class:`ShieldedVecEnv` puts in the first slot of each
    env and records, over the env-steps of the rollout, ``shield/intervention_rate`` (env-steps
    with any agent overridden), ``shield/agent_intervention_rate``, ``shield/certified_fraction``
    (env-steps taken from a state with every pair certified), ``shield/event_<name>`` counts,
    ``shield/collisions_after_guarded`` (collisions after a step whose event was ``None``: 0 when
    the guarantees hold), ``shield/collision_rate`` (env-steps ending in a collision),
    ``shield/mean_correction_norm`` and the running ``shield/total_interventions``.
    :attr:`totals` keeps the whole run's counts.

    Remember that PPO's buffer holds the **proposed** actions (module docstring).

    :param verbose: SB3 verbosity.
    """

    _KEYS = ("steps", "intervened", "agents", "certified", "collided", "guarded_collisions")

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.totals: dict[str, float] = self._zero()
        self._window: dict[str, float] = self._zero()
        self._n_agents = 1
        self._warned = False

    @staticmethod
    def _zero() -> dict[str, float]:
        out = dict.fromkeys(ShieldStatsCallback._KEYS, 0)
        out.update({f"event_{e}": 0 for e in EVENTS}, correction=0.0)
        return out

    def _on_training_start(self) -> None:
        n = self.training_env.get_attr("n_agents")[0] if self.training_env is not None else 1
        self._n_agents = int(n)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            s = info.get("shield_env")
            if s is None:
                continue
            for acc in (self._window, self.totals):
                acc["steps"] += 1
                acc["intervened"] += int(s["intervened"])
                acc["agents"] += int(s["agents"])
                acc["certified"] += int(s["certified"])
                acc["collided"] += int(s["collided"])
                acc["correction"] += float(s["correction"])
                if s["event"] is None:
                    acc["guarded_collisions"] += int(s["collided"])
                else:
                    acc[f"event_{s['event']}"] += 1
        return True

    def _on_rollout_end(self) -> None:
        w = self._window
        if w["steps"] == 0:
            if not self._warned:
                warnings.warn(
                    "ShieldStatsCallback: no shield info in the infos; train on a ShieldedVecEnv",
                    stacklevel=2,
                )
                self._warned = True
            return
        steps = w["steps"]
        record = self.logger.record
        record("shield/intervention_rate", w["intervened"] / steps)
        record("shield/agent_intervention_rate", w["agents"] / (steps * self._n_agents))
        record("shield/certified_fraction", w["certified"] / steps)
        record("shield/collision_rate", w["collided"] / steps)
        record("shield/collisions_after_guarded", w["guarded_collisions"])
        for e in EVENTS:
            record(f"shield/event_{e}", w[f"event_{e}"])
        record("shield/mean_correction_norm", w["correction"] / max(1, w["agents"]))
        record("shield/total_interventions", self.totals["intervened"])
        self._window = self._zero()

    def summary(self) -> dict[str, Any]:
        """The whole run's figures (rates over all env-steps, counts)."""
        t = self.totals
        steps = max(1, t["steps"])
        return {
            "env_steps": int(t["steps"]),
            "intervention_rate": t["intervened"] / steps,
            "agent_intervention_rate": t["agents"] / (steps * self._n_agents),
            "certified_fraction": t["certified"] / steps,
            "collision_rate": t["collided"] / steps,
            "collisions_after_guarded": int(t["guarded_collisions"]),
            "events": {e: int(t[f"event_{e}"]) for e in EVENTS},
        }


# -- training -----------------------------------------------------------------------------------
def train_rl_shielded(
    scenario: Scenario,
    certificate: Certificate | str | os.PathLike,
    config: Any = None,
    out_dir: str | os.PathLike | None = None,
    init: PolicySet | None = None,
    *,
    mode: str = "shield",
    intervention_penalty: float = 0.0,
    horizon: int | None = None,
    log_formats: Sequence[str] | None = None,
    callback: ShieldStatsCallback | None = None,
) -> tuple[Any, PolicySet, dict[str, Any]]:
    """:func:`training.rl.train_rl` with the shield in the loop (:class:`ShieldedVecEnv`).

    The model is :func:`training.rl.make_ppo`'s (same hyper-parameters, seeding, optional warm
    start), moved onto a :class:`ShieldedVecEnv` with ``set_env``, and trained with a
    :class:`ShieldStatsCallback`. PPO's buffer holds the proposed actions (module docstring).

    :param scenario: the scenario.
    :param certificate: the backup pair's certificate (or its path).
    :param config: a :class:`training.rl.RLConfig`.
    :param out_dir: where the exported policies, ``model.zip``, ``summary.json`` and the SB3
        log (``progress.csv``, with the ``shield/...`` columns) go.
    :param init: optional BC policies to warm-start the actor.
    :param mode: ``"shield"`` (override, default) or ``"flag"`` (report only).
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param horizon: steps ahead to certify.
    :param log_formats: SB3 logger formats (default ``["csv"]`` when ``out_dir`` is given;
        without ``out_dir`` only ``"stdout"``, as file formats need a folder).
    :param callback: the statistics callback (default: a new :class:`ShieldStatsCallback`).
    :return: the model, the exported policy set and the summary (``summary["shield"]``).
    :raises ValueError: file formats in ``log_formats`` without ``out_dir``.
    """
    import torch
    from stable_baselines3.common.logger import HumanOutputFormat, Logger, configure

    from training.rl import RLConfig, learn_and_export, make_ppo, warm_start_actor

    if out_dir is None and log_formats and set(log_formats) - {"stdout"}:  # before building
        raise ValueError(f"log_formats: {list(log_formats)} write files; pass out_dir")
    config = config or RLConfig()
    torch.set_num_threads(1)
    certificate, backup, cert_path = resolve_certificate(certificate, scenario)
    cert_path = None if cert_path is None else str(cert_path)
    venv = VecMonitor(
        ShieldedVecEnv(
            scenario,
            certificate,
            config.n_envs,
            seed=config.seed,
            ego=config.ego,
            mode=mode,
            intervention_penalty=intervention_penalty,
            horizon=horizon,
            backup=backup,
        )
    )
    model = make_ppo(scenario, config)
    if init is not None:
        warm_start_actor(model, init, scenario)
    model.set_env(venv)
    if log_formats is None and out_dir is not None:
        log_formats = ["csv"]
    if log_formats:
        if out_dir is None:  # stdout only: no folder (SB3's configure would make a temp one)
            model.set_logger(Logger(None, [HumanOutputFormat(sys.stdout)]))
        else:
            model.set_logger(configure(str(Path(out_dir)), list(log_formats)))
    callback = callback if callback is not None else ShieldStatsCallback()

    def shield_summary() -> dict[str, Any]:
        return {
            "shield": {
                "certificate": cert_path,
                "mode": mode,
                "intervention_penalty": float(intervention_penalty),
                "buffer_action": "proposed",
                **callback.summary(),
            }
        }

    return learn_and_export(
        model,
        scenario,
        config,
        out_dir,
        warm_start=init is not None,
        callback=callback,
        extra_summary=shield_summary,
    )
