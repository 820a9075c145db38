"""PPO (Stable-Baselines3) with a verifiable ReLU actor, parameter sharing over agents.

The actor is SB3's ``MlpPolicy`` with ``activation_fn=ReLU``: its mean action is
``action_net(policy_net(z))``, a ``Linear``/``ReLU`` network of the slot's ego-centric view
``z = M_i y + o_i`` (see :mod:`training.vec_env`). :func:`export_actor` folds each agent's view
into the first layer and writes one plain ReLU network of the joint state per agent, in the same
format as behavior cloning, so :mod:`shield` verifies an RL policy exactly like a BC one (the
exported network gives the deterministic action *before* clipping; U is applied by the system).

:func:`warm_start_actor` copies a BC policy into the actor after construction (SB3 initialises
its own weights when the model is built). :func:`train_rl_shielded` trains with the runtime
shield in the loop (:class:`training.vec_env.ShieldedVecEnv`, statistics by
:class:`training.callbacks.ShieldStatsCallback`).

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
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from rebar_env.scenarios import Scenario
from shield.certificate import Certificate, load_policies, open_certificate
from shield.network import ReLUNetwork
from training.configs import RLConfig
from training.io import write_json
from training.policies import (
    PolicySet,
    ego_transform,
    fold_input_affine,
    module_to_network,
    save_policy,
)
from training.seeding import seed_everything
from training.vec_env import make_vec_env

__all__ = [
    "RLConfig",
    "actor_network",
    "export_actor",
    "make_ppo",
    "train_rl",
    "train_rl_shielded",
    "warm_start_actor",
]


def make_ppo(scenario: Scenario, config: RLConfig) -> Any:
    """A PPO model with ReLU actor and critic on :func:`training.vec_env.make_vec_env`.

    Its logger records in memory and writes nowhere (SB3's default logger makes an empty
    ``SB3-<date>`` folder in the temp directory on every ``learn``); pass a logger of your own
    with ``model.set_logger`` to write one.

    :param scenario: the scenario.
    :param config: hyper-parameters.
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    seed_everything(config.seed)
    env = make_vec_env(scenario, config.n_envs, seed=config.seed, ego=config.ego)
    policy_kwargs = dict(
        activation_fn=nn.ReLU,
        net_arch=dict(pi=list(config.pi), vf=list(config.vf)),
        log_std_init=config.log_std_init,
    )
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        ent_coef=config.ent_coef,
        policy_kwargs=policy_kwargs,
        seed=config.seed,
        device=config.device,
        verbose=0,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def actor_network(model: Any) -> ReLUNetwork:
    """The actor's mean network ``action_net(policy_net(z))`` as a :class:`ReLUNetwork` of ``z``.

    :param model: an SB3 PPO (or A2C) model with an ``MlpPolicy``.
    :raises ValueError: non-ReLU activations or a non-flatten features extractor.
    """
    policy = model.policy
    extractor = type(policy.pi_features_extractor).__name__
    if extractor != "FlattenExtractor":
        raise ValueError(f"actor: features extractor {extractor} cannot be exported")
    seq = nn.Sequential(*policy.mlp_extractor.policy_net, policy.action_net)
    return module_to_network(seq, source="sb3-actor")


def _view_maps(scenario: Scenario, ego: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    d = scenario.system.joint_state_dim
    if ego:
        return [ego_transform(scenario.goals, i) for i in range(scenario.n_agents)]
    return [(np.eye(d), np.zeros(d)) for _ in range(scenario.n_agents)]


def export_actor(
    model: Any,
    scenario: Scenario,
    out_dir: str | os.PathLike | None = None,
    ego: bool = True,
    **metadata: Any,
) -> PolicySet:
    """Per-agent ReLU networks of the joint state from a parameter-shared actor.

    :param model: the trained PPO model.
    :param scenario: its scenario.
    :param out_dir: if given, write ``agent_<i>.npz`` + ``.json`` there.
    :param ego: whether the model was trained on ego-centric views.
    :param metadata: more JSON fields.
    """
    shared = actor_network(model)
    nets = []
    for i, (m, o) in enumerate(_view_maps(scenario, ego)):
        net = fold_input_affine(shared, m, o, source=f"sb3-actor->agent_{i}")
        nets.append(net)
        if out_dir is not None:
            save_policy(
                net,
                Path(out_dir) / f"agent_{i}.npz",
                scenario=scenario.name,
                agent=i,
                trainer="ppo",
                ego=ego,
                system_hash=scenario.system.content_hash(),
                **metadata,
            )
    return PolicySet.for_system(nets, scenario.system)


def warm_start_actor(model: Any, policies: PolicySet, scenario: Scenario, agent: int = 0) -> None:
    """Copy agent ``agent``'s BC network into the shared actor (in the actor's input coordinates).

    :param model: a freshly built PPO model.
    :param policies: the BC policies (the actor's hidden sizes must match).
    :param scenario: the scenario.
    :param agent: whose network seeds the shared actor.
    :raises ValueError: architecture mismatch.
    """
    m, o = _view_maps(scenario, model.get_env().get_attr("ego")[0])[agent]
    inv = np.linalg.inv(m)
    net = fold_input_affine(policies.networks[agent], inv, -inv @ o)
    linears = [x for x in model.policy.mlp_extractor.policy_net if isinstance(x, nn.Linear)]
    linears.append(model.policy.action_net)
    sizes = [lin.out_features for lin in linears[:-1]]
    if sizes != net.hidden_sizes:
        raise ValueError(
            f"warm start: BC policy has hidden sizes {net.hidden_sizes}, the actor has {sizes}"
        )
    with torch.no_grad():
        for lin, w, b in zip(linears, net.weights, net.biases, strict=True):
            lin.weight.copy_(torch.as_tensor(w, dtype=lin.weight.dtype))
            lin.bias.copy_(torch.as_tensor(b, dtype=lin.bias.dtype))


def train_rl(
    scenario: Scenario,
    config: RLConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    init: PolicySet | None = None,
) -> tuple[Any, PolicySet, dict[str, Any]]:
    """Train PPO and export the actor.

    :param scenario: the scenario.
    :param config: hyper-parameters.
    :param out_dir: where the exported policies, ``model.zip`` and ``summary.json`` go.
    :param init: optional BC policies to warm-start the actor.
    :return: the model, the exported policy set and the summary.
    """
    config = config or RLConfig()
    torch.set_num_threads(1)
    model = make_ppo(scenario, config)
    if init is not None:
        warm_start_actor(model, init, scenario)
    return learn_and_export(model, scenario, config, out_dir, warm_start=init is not None)


def learn_and_export(
    model: Any,
    scenario: Scenario,
    config: RLConfig,
    out_dir: str | os.PathLike | None,
    *,
    warm_start: bool,
    callback: Any = None,
    extra_summary: dict[str, Any] | None = None,
) -> tuple[Any, PolicySet, dict[str, Any]]:
    """Run ``model.learn``, export the actor, and write ``model.zip`` and ``summary.json``.

    :param model: a PPO model from :func:`make_ppo` (on any VecEnv).
    :param scenario: the scenario it trains on.
    :param config: the run's configuration (recorded in the summary).
    :param out_dir: where to write the policies, model and summary (``None``: nowhere).
    :param warm_start: whether the actor was initialised from a BC policy.
    :param callback: an SB3 callback for ``learn``.
    :param extra_summary: more summary fields (e.g. the shield's statistics), computed after
        training: a callable ``() -> dict`` or a dict.
    :return: ``(model, policies, summary)``.
    """
    start = time.perf_counter()
    model.learn(
        total_timesteps=config.total_timesteps, callback=callback, progress_bar=config.progress
    )
    wall = time.perf_counter() - start
    ep = list(model.ep_info_buffer)
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "trainer": "ppo",
        "total_timesteps": int(model.num_timesteps),
        "wall_time_s": wall,
        "recent_episode_return": float(np.mean([e["r"] for e in ep])) if ep else None,
        "recent_episode_length": float(np.mean([e["l"] for e in ep])) if ep else None,
        "warm_start": warm_start,
        "config": asdict(config),
    }
    if extra_summary is not None:
        summary.update(extra_summary() if callable(extra_summary) else extra_summary)
    policies = export_actor(model, scenario, out_dir, ego=config.ego)
    if out_dir is not None:
        out = Path(out_dir)
        model.save(out / "model.zip")
        summary["policies"] = str(out)
        summary["sha256"] = policies.sha256()
        write_json(out / "summary.json", summary)
    return model, policies, summary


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
    stopping_plan: bool = False,
    log_formats: Sequence[str] | None = None,
    callback: Any = None,
) -> tuple[Any, PolicySet, dict[str, Any]]:
    """:func:`train_rl` with the shield in the loop (:class:`training.vec_env.ShieldedVecEnv`).

    The model is :func:`make_ppo`'s (same hyper-parameters, seeding, optional warm start), moved
    onto a :class:`~training.vec_env.ShieldedVecEnv` with ``set_env``, and trained with a
    :class:`~training.callbacks.ShieldStatsCallback`. PPO's buffer holds the proposed actions
    (module docstring).

    :param scenario: the scenario.
    :param certificate: the backup pair's certificate (or its path).
    :param config: an :class:`RLConfig`.
    :param out_dir: where the exported policies, ``model.zip``, ``summary.json`` and the SB3
        log (``progress.csv``, with the ``shield/...`` columns) go.
    :param init: optional BC policies to warm-start the actor.
    :param mode: ``"shield"`` (override, default) or ``"flag"`` (report only).
    :param intervention_penalty: subtracted from an overridden agent's reward.
    :param horizon: steps ahead to certify.
    :param stopping_plan: the shield's stopping plans too (``ShieldWrapper(stopping_plan=...)``).
    :param log_formats: SB3 logger formats (default ``["csv"]`` when ``out_dir`` is given;
        without ``out_dir`` only ``"stdout"``, as file formats need a folder).
    :param callback: the statistics callback (default: a new :class:`ShieldStatsCallback`).
    :return: the model, the exported policy set and the summary (``summary["shield"]``).
    :raises ValueError: file formats in ``log_formats`` without ``out_dir``.
    """
    from stable_baselines3.common.logger import HumanOutputFormat, Logger, configure
    from stable_baselines3.common.vec_env import VecMonitor

    from training.callbacks import ShieldStatsCallback
    from training.vec_env import ShieldedVecEnv

    if out_dir is None and log_formats and set(log_formats) - {"stdout"}:  # before building
        raise ValueError(f"log_formats: {list(log_formats)} write files; pass out_dir")
    config = config or RLConfig()
    torch.set_num_threads(1)
    certificate = open_certificate(certificate, scenario.system, f"scenario {scenario.name!r}")
    backup = load_policies(certificate)
    cert_path = None if certificate.source is None else str(certificate.source)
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
            stopping_plan=stopping_plan,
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
