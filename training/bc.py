"""Behavior cloning of verifiable ReLU policies (reads top to bottom, CleanRL style).

1. Split each agent's ``(observation, expert action)`` pairs into train / validation.
2. Standardise the inputs with the training statistics (folded into the first layer on export,
   so the saved file is a plain ReLU network of the raw joint state).
3. Fit a ``Linear``/``ReLU`` MLP with MSE and Adam (weight decay), halving the learning rate on
   plateaus and stopping early; every improvement of the validation loss is saved atomically,
   so an interrupted run leaves the last complete checkpoint readable.
4. Save ``agent_<i>.npz`` (the verifier's format) + ``agent_<i>.json`` and ``summary.json``.

With ``shared=True`` one network is trained on every agent's data seen through its ego-centric
view (:func:`training.policies.ego_transform`); each agent's exported file is that network with
the agent's view folded into the first layer.

:func:`dagger` adds states visited by the learner, relabelled by the expert, and retrains.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm.auto import tqdm

from rebar_env.scenarios import Scenario
from shield.network import ReLUNetwork
from training.configs import BCConfig
from training.datasets import Dataset, Policy, collect_rollouts
from training.io import write_json
from training.policies import (
    PolicySet,
    ego_transform,
    fold_input_affine,
    make_mlp,
    module_to_network,
    save_policy,
)
from training.seeding import seed_everything

__all__ = ["AgentFit", "BCConfig", "BCResult", "dagger", "default_hidden_sizes", "train_bc"]


def default_hidden_sizes(scenario: Scenario) -> list[int]:
    """[10, 10] for the two-agent scenarios (the paper's pair), [20, 20] for more agents.

    :param scenario: the scenario.
    """
    return [10, 10] if scenario.n_agents == 2 else [20, 20]


@dataclass
class AgentFit:
    """The outcome of fitting one network.

    :param network: the exported network (raw joint state in, control out).
    :param train_loss: MSE of the best network on the training split.
    :param val_loss: MSE of the best network on the validation split.
    :param baseline_val_loss: validation MSE of predicting the training mean.
    :param epochs: epochs run; ``best_epoch`` the one kept.
    """

    network: ReLUNetwork
    train_loss: float
    val_loss: float
    baseline_val_loss: float
    epochs: int
    best_epoch: int
    n_train: int
    n_val: int
    history: list[dict[str, float]] = field(default_factory=list)


@dataclass
class BCResult:
    """Networks, losses and the policy set of a behavior-cloning run."""

    policies: PolicySet
    fits: list[AgentFit]
    config: BCConfig
    wall_time: float
    summary: dict[str, Any]


def _mse(module: nn.Module, x: torch.Tensor, y: torch.Tensor, chunk: int = 262_144) -> float:
    total = 0.0
    with torch.no_grad():
        for s in range(0, x.shape[0], chunk):
            total += float(((module(x[s : s + chunk]) - y[s : s + chunk]) ** 2).sum())
    return total / max(1, y.numel())


def _fit(
    x: NDArray,
    y: NDArray,
    val_mask: NDArray[np.bool_],
    hidden: list[int],
    config: BCConfig,
    desc: str,
    on_improve: Callable[[ReLUNetwork], None] | None = None,
    init: ReLUNetwork | None = None,
) -> AgentFit:
    """Fit one MLP on inputs ``x`` (M, D), targets ``y`` (M, 2); export in ``x`` coordinates."""
    xt = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    yt = torch.as_tensor(np.asarray(y), dtype=torch.float64)
    vm = torch.as_tensor(val_mask)
    x_tr, y_tr, x_va, y_va = xt[~vm], yt[~vm], xt[vm], yt[vm]
    if x_tr.shape[0] == 0 or x_va.shape[0] == 0:
        raise ValueError(f"dataset: {xt.shape[0]} samples are too few for a train/validation split")
    mean = x_tr.mean(0)
    std = x_tr.std(0).clamp_min(1e-6)
    x_tr = (x_tr - mean) / std
    x_va = (x_va - mean) / std
    scale = np.diag(1.0 / std.numpy())
    offset = -mean.numpy() / std.numpy()

    module = make_mlp(xt.shape[1], hidden, yt.shape[1])
    if init is not None:  # warm start: express init in standardised coordinates
        inv = fold_input_affine(init, np.diag(std.numpy()), mean.numpy())
        linears = [m for m in module if isinstance(m, nn.Linear)]
        if [lin.out_features for lin in linears[:-1]] == inv.hidden_sizes:
            with torch.no_grad():
                for lin, w, b in zip(linears, inv.weights, inv.biases, strict=True):
                    lin.weight.copy_(torch.as_tensor(w))
                    lin.bias.copy_(torch.as_tensor(b))
    opt = torch.optim.Adam(module.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=config.lr_patience)
    baseline = float(((y_va - y_tr.mean(0)) ** 2).mean())
    gen = torch.Generator().manual_seed(config.seed)
    n_tr = x_tr.shape[0]
    steps = math.ceil(n_tr / config.batch_size)
    if config.steps_per_epoch is not None:
        steps = min(steps, config.steps_per_epoch)

    def export() -> ReLUNetwork:
        return fold_input_affine(module_to_network(module), scale, offset)

    best_val, best_state, best_epoch, stale = _mse(module, x_va, y_va), None, 0, 0
    best_state = {k: v.clone() for k, v in module.state_dict().items()}
    if on_improve is not None:
        on_improve(export())
    history: list[dict[str, float]] = []
    bar = tqdm(range(1, config.epochs + 1), desc=desc, disable=not config.progress, leave=True)
    epoch = 0
    for epoch in bar:
        perm = torch.randperm(n_tr, generator=gen)
        run = 0.0
        module.train()
        for s in range(steps):
            idx = perm[s * config.batch_size : (s + 1) * config.batch_size]
            loss = ((module(x_tr[idx]) - y_tr[idx]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run += loss.item()
        val = _mse(module, x_va, y_va)
        sched.step(val)
        history.append({"epoch": epoch, "train_loss": run / steps, "val_loss": val})
        if val < best_val * (1.0 - config.min_rel_improvement):
            best_val, best_epoch, stale = val, epoch, 0
            best_state = {k: v.clone() for k, v in module.state_dict().items()}
            if on_improve is not None:
                on_improve(export())
        else:
            stale += 1
        bar.set_postfix(train=f"{run / steps:.3g}", val=f"{val:.3g}", best=f"{best_val:.3g}")
        if stale >= config.patience:
            break
    bar.close()
    module.load_state_dict(best_state)
    return AgentFit(
        network=export(),
        train_loss=_mse(module, x_tr, y_tr),
        val_loss=best_val,
        baseline_val_loss=baseline,
        epochs=epoch,
        best_epoch=best_epoch,
        n_train=int(n_tr),
        n_val=int(x_va.shape[0]),
        history=history,
    )


def train_bc(
    scenario: Scenario,
    dataset: Dataset,
    config: BCConfig | None = None,
    out_dir: str | os.PathLike | None = None,
    extra_summary: dict[str, Any] | None = None,
    init: PolicySet | None = None,
) -> BCResult:
    """Clone the expert of ``dataset`` into one ReLU policy per agent (or one shared).

    :param scenario: the scenario the data is for (sizes and control limits).
    :param dataset: observations and expert labels (see :mod:`training.datasets`).
    :param config: hyper-parameters (defaults: :class:`BCConfig`).
    :param out_dir: if given, write ``agent_<i>.npz`` + ``.json`` at every improvement and
        ``summary.json`` at the end.
    :param extra_summary: more fields for ``summary.json``.
    :param init: warm-start networks (e.g. the previous DAgger iteration), same architecture.
    :raises ValueError: dataset and scenario disagree, or a bad configuration.
    """
    config = config or BCConfig()
    sys_ = scenario.system
    if dataset.n_agents != sys_.n_agents or dataset.obs_dim != sys_.joint_state_dim:
        raise ValueError(
            f"dataset: {dataset.n_agents} agents with {dataset.obs_dim}-dim observations, "
            f"scenario {scenario.name!r} has {sys_.n_agents} with {sys_.joint_state_dim}"
        )
    if not 0.0 < config.val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in (0, 1), got {config.val_fraction!r}")
    for name in ("epochs", "batch_size", "patience"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name}: must be >= 1, got {getattr(config, name)!r}")
    hidden = list(config.hidden_sizes or default_hidden_sizes(scenario))
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    rng = seed_everything(config.seed)
    start = time.perf_counter()
    m = len(dataset)
    val_mask = np.zeros(m, dtype=bool)
    val_mask[rng.permutation(m)[: max(1, int(round(config.val_fraction * m)))]] = True
    out = None if out_dir is None else Path(out_dir)
    meta_common = {
        "scenario": scenario.name,
        "expert": dataset.meta.get("expert"),
        "data_size": m,
        "system_hash": sys_.content_hash(),
        "trainer": "bc",
        "shared": config.shared,
    }

    def saver(agent: int, fit_meta: dict[str, Any]) -> Callable[[ReLUNetwork], None] | None:
        if out is None:
            return None
        return lambda net: save_policy(
            net, out / f"agent_{agent}.npz", agent=agent, **meta_common, **fit_meta
        )

    fits: list[AgentFit] = []
    nets: list[ReLUNetwork] = []
    if not config.shared:
        for i in range(sys_.n_agents):
            x, y = dataset.agent_data(i)
            fit = _fit(
                x,
                y,
                val_mask,
                hidden,
                config,
                f"bc agent_{i}",
                on_improve=saver(i, {"status": "checkpoint"}),
                init=None if init is None else init.networks[i],
            )
            fits.append(fit)
            nets.append(fit.network)
    else:
        views = [ego_transform(scenario.goals, i) for i in range(sys_.n_agents)]
        xs = [
            dataset.agent_data(i)[0].astype(np.float64) @ mv.T + ov
            for i, (mv, ov) in enumerate(views)
        ]
        x = np.concatenate(xs)
        y = np.concatenate([dataset.agent_data(i)[1] for i in range(sys_.n_agents)])
        vm = np.tile(val_mask, sys_.n_agents)
        init_net = None
        if init is not None:  # undo agent 0's view: the shared network is in ego coordinates
            mv, ov = views[0]
            inv = np.linalg.inv(mv)
            init_net = fold_input_affine(init.networks[0], inv, -inv @ ov)

        def save_all(net: ReLUNetwork) -> None:
            if out is None:
                return
            for i, (mv, ov) in enumerate(views):
                save_policy(
                    fold_input_affine(net, mv, ov),
                    out / f"agent_{i}.npz",
                    agent=i,
                    **meta_common,
                    status="checkpoint",
                )

        fit = _fit(x, y, vm, hidden, config, "bc shared", on_improve=save_all, init=init_net)
        for i, (mv, ov) in enumerate(views):
            fits.append(fit)
            nets.append(fold_input_affine(fit.network, mv, ov, source=f"shared->agent_{i}"))
    # Static agents (an obstacle that never moves) get an exactly zero output layer: a fitted
    # network only approximates zero (about 1e-8), and a drifting "static" agent would leave its
    # pinned domain, which the verifier and the online check rely on.
    for i in scenario.static_agents:
        net = nets[i]
        nets[i] = ReLUNetwork(
            net.weights[:-1] + (np.zeros_like(net.weights[-1]),),
            net.biases[:-1] + (np.zeros_like(net.biases[-1]),),
            source=f"static agent_{i}",
        )
    wall = time.perf_counter() - start
    policies = PolicySet.for_system(nets, sys_)
    agents = []
    for i, (fit, net) in enumerate(zip(fits, nets, strict=True)):
        info = {
            "agent": i,
            "train_loss": fit.train_loss,
            "val_loss": fit.val_loss,
            "baseline_val_loss": fit.baseline_val_loss,
            "epochs": fit.epochs,
            "best_epoch": fit.best_epoch,
            "n_train": fit.n_train,
            "n_val": fit.n_val,
            "sha256": net.sha256(),
        }
        agents.append(info)
        if out is not None:
            save_policy(
                net,
                out / f"agent_{i}.npz",
                **meta_common,
                **info,
                status="final",
                hidden_sizes=hidden,
            )
    summary = {
        "scenario": scenario.name,
        "expert": dataset.meta.get("expert"),
        "data_size": m,
        "dataset_sources": dataset.meta.get("sources", []),
        "hidden_sizes": hidden,
        "val_loss": float(np.mean([a["val_loss"] for a in agents])),
        "train_loss": float(np.mean([a["train_loss"] for a in agents])),
        "baseline_val_loss": float(np.mean([a["baseline_val_loss"] for a in agents])),
        "agents": agents,
        "config": asdict(config),
        "wall_time_s": wall,
        **(extra_summary or {}),
    }
    if out is not None:
        summary["policies"] = str(out)
        write_json(out / "summary.json", summary)
    return BCResult(policies, fits, config, wall, summary)


def dagger(
    scenario: Scenario,
    expert: Policy,
    dataset: Dataset,
    config: BCConfig | None = None,
    *,
    iterations: int = 3,
    episodes: int = 200,
    beta: float = 0.5,
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
) -> tuple[BCResult, Dataset]:
    """DAgger: train, roll out the learner, relabel what it visited with the expert, retrain.

    :param scenario: the scenario.
    :param expert: the expert callable (labels).
    :param dataset: the initial data (uniform and/or expert rollouts).
    :param config: BC hyper-parameters.
    :param iterations: relabel-and-retrain rounds after the first fit.
    :param episodes: learner episodes per round.
    :param beta: initial probability that an episode is driven by the expert; decays as
        ``beta ** k`` in round ``k``.
    :param seed: seeds the rollouts.
    :param out_dir: where the final policies go (intermediate rounds are not saved).
    :return: the last round's result and the aggregated dataset.
    """
    config = config or BCConfig()
    result = train_bc(scenario, dataset, config, None if iterations else out_dir)
    for k in range(1, iterations + 1):
        new = collect_rollouts(
            scenario,
            expert,
            episodes,
            seed=seed + k,
            actor=result.policies,
            beta=beta**k,
            progress=config.progress,
        )
        dataset = dataset.concat(new)
        last = k == iterations
        result = train_bc(
            scenario,
            dataset,
            config,
            out_dir if last else None,
            extra_summary={"dagger_iterations": iterations, "dagger_episodes": episodes},
            init=result.policies,
        )
    return result, dataset
