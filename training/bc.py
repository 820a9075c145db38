"""Behavior cloning of verifiable ReLU policies (reads top to bottom, CleanRL style).

1. Split each agent's ``(observation, expert action)`` pairs into train / validation.
2. Standardise the inputs with the training statistics (folded into the first layer on export,
   so the saved file is a plain ReLU network of the raw joint state).
3. Fit a ``Linear``/``ReLU`` MLP with MSE and Adam (weight decay), halving the learning rate on
   plateaus and stopping early; every improvement of the validation loss is saved atomically,
   so an interrupted run leaves the last complete checkpoint readable.
4. Save ``agent_<i>.npz`` (the verifier's format) + ``agent_<i>.json`` and ``summary.json``.

With ``verifiable=True`` (:class:`BCConfig`) the fit is trained for verification (Xiao, Tjeng,
Shafiullah and Madry, ICLR 2019): the loss adds a ReLU-stability term on the interval bounds of
every hidden neuron over boxes of measured states (:func:`stability_loss`) and an L1 term; after
the fit the smallest weights are set to exactly zero and a short fine-tune keeps them there. The
verifier then needs fewer binaries (:func:`training.stability.verifier_binaries`, recorded in the
sidecars and ``summary.json`` for every run).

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
from shield.verify.bounds import affine_bounds
from shield.verify.uncertainty import (
    full_region,
    measurement_box,
    measurement_domain,
    noise_radius,
)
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
from training.stability import Stabilised, stabilise_neurons, verifier_binaries

__all__ = [
    "AgentFit",
    "BCConfig",
    "BCResult",
    "StabilityBoxes",
    "VERIFIABLE_FIELDS",
    "dagger",
    "default_hidden_sizes",
    "prune_masks",
    "stability_loss",
    "train_bc",
]

VERIFIABLE_FIELDS = (
    "verifiable",
    "stability_weight",
    "stability_boxes",
    "stability_box_fraction",
    "l1_weight",
    "prune_fraction",
    "finetune_epochs",
    "stabilise_tolerance",
)
"""The :class:`BCConfig` fields of training for verification (recorded in every sidecar)."""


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
    module: nn.Module | None = None
    """The trained torch module, on standardised inputs ``(x - input_mean) / input_std``."""
    input_mean: NDArray[np.float64] | None = None
    input_std: NDArray[np.float64] | None = None
    pruned: int = 0
    """Weights held at exactly zero (``verifiable`` with pruning), of ``n_weights``."""
    n_weights: int = 0


@dataclass(frozen=True)
class StabilityBoxes:
    """Where the ReLU-stability term looks, in the coordinates of a fit's raw inputs ``x``.

    :param fixed_low: ``(K, D)`` lower corners of boxes used at every step (the verifier's own
        box of each pair: measured states that can reach the collision set in one step).
    :param fixed_high: ``(K, D)`` upper corners.
    :param half_width: ``(D,)`` half-width of the boxes around training states.
    :param domain_low: ``(D,)`` the measured-state domain the boxes are clipped to.
    :param domain_high: ``(D,)``.
    """

    fixed_low: NDArray[np.float64]
    fixed_high: NDArray[np.float64]
    half_width: NDArray[np.float64]
    domain_low: NDArray[np.float64]
    domain_high: NDArray[np.float64]


def stability_loss(module: nn.Module, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Xiao et al.'s ReLU-stability loss: ``mean(-tanh(1 + l * u))`` over every hidden neuron and
    box, ``[l, u]`` its interval (IBP) pre-activation bounds for inputs in the box (differentiable).

    It is near ``-1`` for a neuron whose bounds have one sign (stable: no binary) and near ``+1``
    for one that straddles zero widely.

    :param module: a ``Linear``/``ReLU`` MLP.
    :param low: ``(K, D)`` lower corners of the input boxes.
    :param high: ``(K, D)`` upper corners.
    """
    linears = [m for m in module if isinstance(m, nn.Linear)]
    mid, rad = (low + high) / 2, (high - low) / 2
    terms = []
    for lin in linears[:-1]:
        zm = mid @ lin.weight.T + lin.bias
        zr = rad @ lin.weight.abs().T
        lo, hi = zm - zr, zm + zr
        terms.append(-torch.tanh(1.0 + lo * hi))
        lo, hi = torch.relu(lo), torch.relu(hi)
        mid, rad = (lo + hi) / 2, (hi - lo) / 2
    return torch.cat(terms, dim=1).mean()


def _l1(module: nn.Module) -> torch.Tensor:
    return sum(m.weight.abs().sum() for m in module if isinstance(m, nn.Linear))


def prune_masks(module: nn.Module, fraction: float) -> list[torch.Tensor]:
    """Masks of the ``Linear`` weights keeping all but the ``fraction`` of smallest magnitude
    (all layers ranked together; ``1.0`` keeps, ``0.0`` prunes).

    :param module: a ``Linear``/``ReLU`` MLP.
    :param fraction: share of the weights to prune, in ``[0, 1)``.
    """
    weights = [m.weight.detach() for m in module if isinstance(m, nn.Linear)]
    flat = torch.cat([w.abs().reshape(-1) for w in weights])
    k = int(fraction * flat.numel())
    keep = torch.ones_like(flat)
    if k > 0:
        keep[torch.argsort(flat, stable=True)[:k]] = 0.0
    masks, start = [], 0
    for w in weights:
        masks.append(keep[start : start + w.numel()].reshape(w.shape))
        start += w.numel()
    return masks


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
    boxes: StabilityBoxes | None = None,
) -> AgentFit:
    """Fit one MLP on inputs ``x`` (M, D), targets ``y`` (M, 2); export in ``x`` coordinates.

    With ``config.verifiable`` the loss adds the stability term on ``boxes`` and the L1 term,
    and the fit ends with pruning and a masked fine-tune (the model kept is the best on the
    validation objective: MSE plus the weighted stability term on fixed validation boxes).
    """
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
    verifiable = config.verifiable and boxes is not None
    gen = torch.Generator().manual_seed(config.seed)
    if verifiable:

        def std_of(v: NDArray) -> torch.Tensor:
            return (torch.as_tensor(np.asarray(v, np.float64)) - mean) / std

        fixed_lo, fixed_hi = std_of(boxes.fixed_low), std_of(boxes.fixed_high)
        half = torch.as_tensor(np.asarray(boxes.half_width, np.float64)) / std
        dom_lo, dom_hi = std_of(boxes.domain_low), std_of(boxes.domain_high)
        n_box = max(0, int(config.stability_boxes))

        def around(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            lo = torch.maximum(torch.minimum(c - half, dom_hi), dom_lo)
            hi = torch.minimum(torch.maximum(c + half, dom_lo), dom_hi)
            return torch.cat([fixed_lo, lo]), torch.cat([fixed_hi, hi])

        val_centres = x_va[torch.randperm(x_va.shape[0], generator=gen)[: max(1, n_box)]]
        val_boxes = around(val_centres)

    def objective(xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor:
        """The training loss on a minibatch (its first states centre the stability boxes)."""
        loss = ((module(xb) - yb) ** 2).mean()
        if verifiable:
            centres = xb[: max(0, int(config.stability_boxes))]
            lo, hi = around(centres)
            loss = loss + config.stability_weight * stability_loss(module, lo, hi)
            loss = loss + config.l1_weight * _l1(module)
        return loss

    def val_objective() -> tuple[float, float]:
        """(validation MSE, the objective the best model is chosen by)."""
        mse = _mse(module, x_va, y_va)
        if not verifiable:
            return mse, mse
        with torch.no_grad():
            rs = float(stability_loss(module, *val_boxes))
        return mse, mse + config.stability_weight * rs

    baseline = float(((y_va - y_tr.mean(0)) ** 2).mean())
    n_tr = x_tr.shape[0]
    steps = math.ceil(n_tr / config.batch_size)
    if config.steps_per_epoch is not None:
        steps = min(steps, config.steps_per_epoch)

    def export() -> ReLUNetwork:
        return fold_input_affine(module_to_network(module), scale, offset)

    linears = [m for m in module if isinstance(m, nn.Linear)]
    masks: list[torch.Tensor] | None = None
    history: list[dict[str, float]] = []
    epoch = best_epoch = 0

    def train(n_epochs: int, lr: float, phase: str) -> tuple[float, float]:
        """Run up to ``n_epochs`` (early stopping), keep the best state; its (MSE, objective)."""
        nonlocal epoch, best_epoch
        opt = torch.optim.Adam(module.parameters(), lr=lr, weight_decay=config.weight_decay)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=0.5, patience=config.lr_patience
        )
        best_mse, best = val_objective()
        best_state = {k: v.clone() for k, v in module.state_dict().items()}
        best_epoch = epoch  # the state this phase starts from
        if on_improve is not None:
            on_improve(export())
        stale = 0
        bar = tqdm(range(1, n_epochs + 1), desc=desc + phase, disable=not config.progress,
                   leave=True)  # fmt: skip
        for _ in bar:
            epoch += 1
            perm = torch.randperm(n_tr, generator=gen)
            run = 0.0
            module.train()
            for s in range(steps):
                idx = perm[s * config.batch_size : (s + 1) * config.batch_size]
                loss = objective(x_tr[idx], y_tr[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if masks is not None:
                    for lin, mask in zip(linears, masks, strict=True):
                        lin.weight.grad.mul_(mask)
                opt.step()
                if masks is not None:
                    with torch.no_grad():
                        for lin, mask in zip(linears, masks, strict=True):
                            lin.weight.mul_(mask)
                run += loss.item()
            val, obj = val_objective()
            sched.step(obj)
            history.append(
                {
                    "epoch": epoch,
                    "train_loss": run / steps,
                    "val_loss": val,
                    "val_objective": obj,
                    "finetune": float(masks is not None),
                }
            )
            if obj < best - config.min_rel_improvement * abs(best):
                best_mse, best, stale, best_epoch = val, obj, 0, epoch
                best_state = {k: v.clone() for k, v in module.state_dict().items()}
                if on_improve is not None:
                    on_improve(export())
            else:
                stale += 1
            bar.set_postfix(train=f"{run / steps:.3g}", val=f"{val:.3g}", best=f"{best:.3g}")
            if stale >= config.patience:
                break
        bar.close()
        module.load_state_dict(best_state)
        return best_mse, best

    best_val, _ = train(config.epochs, config.lr, "")
    pruned = 0
    if verifiable and config.prune_fraction > 0:
        masks = prune_masks(module, config.prune_fraction)
        with torch.no_grad():
            for lin, mask in zip(linears, masks, strict=True):
                lin.weight.mul_(mask)
        pruned = int(sum(int((m == 0).sum()) for m in masks))
        best_val, _ = train(max(0, config.finetune_epochs), config.lr * 0.3, " fine-tune")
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
        module=module,
        input_mean=mean.numpy().copy(),
        input_std=std.numpy().copy(),
        pruned=pruned,
        n_weights=int(sum(lin.weight.numel() for lin in linears)),
    )


def _stability_boxes(
    scenario: Scenario,
    agent: int,
    config: BCConfig,
    view: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> StabilityBoxes:
    """The stability boxes of ``agent``'s network: the verifier's box of each of its pairs (the
    measured states of :func:`shield.verify.uncertainty.full_region`), the half-width of the
    boxes around training states and the measured-state domain, through ``view`` (an affine
    input map ``z = M y + o``, e.g. the ego view; interval images) if given."""
    sys_ = scenario.system
    target = (sys_.collision.H, sys_.collision.d)
    lows, highs = [], []
    for i, j in sys_.pairs:
        if agent not in (i, j):
            continue
        region = full_region(sys_, i, j, target)
        if region is not None:
            lo, hi = measurement_box(sys_, region)
            lows.append(lo)
            highs.append(hi)
    dom_lo, dom_hi = measurement_domain(sys_)
    half = config.stability_box_fraction * (dom_hi - dom_lo) / 2 + noise_radius(sys_)
    if view is not None:
        m, o = view
        boxes = [affine_bounds(m, o, lo, hi) for lo, hi in zip(lows, highs, strict=True)]
        lows, highs = [b[0] for b in boxes], [b[1] for b in boxes]
        dom_lo, dom_hi = affine_bounds(m, o, dom_lo, dom_hi)
        half = np.abs(m) @ half
    d = len(dom_lo)
    return StabilityBoxes(
        np.array(lows).reshape(-1, d), np.array(highs).reshape(-1, d), half, dom_lo, dom_hi
    )


REFIT_SAMPLES = 200_000
"""Training samples the last tightening pass refits output layers on (a seeded subset)."""


def _stabilise(
    scenario: Scenario,
    dataset: Dataset,
    val_mask: NDArray[np.bool_],
    nets: list[ReLUNetwork],
    fits: list[AgentFit],
    config: BCConfig,
) -> tuple[list[ReLUNetwork], Stabilised]:
    """The last tightening pass (:func:`training.stability.stabilise_neurons`) over the fitted
    networks, on the run's validation split (output layers refitted on a seeded subset of the
    training split); each changed fit's torch module, losses and network follow it."""
    sys_ = scenario.system
    train_idx = np.flatnonzero(~val_mask)
    sub = np.sort(np.random.default_rng(config.seed + 1).permutation(train_idx)[:REFIT_SAMPLES])
    val, fit_data = [], []
    for i in range(sys_.n_agents):
        x, y = dataset.agent_data(i)
        val.append((np.asarray(x[val_mask], np.float64), np.asarray(y[val_mask], np.float64)))
        fit_data.append((np.asarray(x[sub], np.float64), np.asarray(y[sub], np.float64)))
    movable = [i for i in range(sys_.n_agents) if i not in scenario.static_agents]
    new, report = stabilise_neurons(
        sys_, nets, val, config.stabilise_tolerance, fit_data=fit_data, agents=movable
    )
    for i, (fit, old, net) in enumerate(zip(fits, nets, new, strict=True)):
        if net is old:
            continue
        linears = [m for m in fit.module if isinstance(m, nn.Linear)]
        with torch.no_grad():  # the pass moves biases (any layer) and refits the output layer
            for lin, b_old, b_new in zip(linears, old.biases, net.biases, strict=True):
                lin.bias.add_(torch.as_tensor(b_new - b_old, dtype=lin.bias.dtype))
            if len(linears) > 1:
                linears[-1].weight.copy_(torch.as_tensor(net.weights[-1]))
                linears[-1].bias.copy_(torch.as_tensor(net.biases[-1]))
        x, y = dataset.agent_data(i)
        x_tr, y_tr = np.asarray(x[~val_mask], np.float64), np.asarray(y[~val_mask], np.float64)
        fit.network, fit.val_loss = net, report.val_after[i]
        fit.train_loss = float(np.mean((net(x_tr) - y_tr) ** 2))
    return new, report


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
                boxes=_stability_boxes(scenario, i, config) if config.verifiable else None,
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

        boxes = None
        if config.verifiable:  # every agent's boxes, seen through its own view
            parts = [_stability_boxes(scenario, i, config, views[i]) for i in range(sys_.n_agents)]
            boxes = StabilityBoxes(
                np.concatenate([b.fixed_low for b in parts]),
                np.concatenate([b.fixed_high for b in parts]),
                np.max([b.half_width for b in parts], axis=0),
                np.min([b.domain_low for b in parts], axis=0),
                np.max([b.domain_high for b in parts], axis=0),
            )
        fit = _fit(x, y, vm, hidden, config, "bc shared", on_improve=save_all, init=init_net,
                   boxes=boxes)  # fmt: skip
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
    stabilised = None
    if config.verifiable and not config.shared and config.stabilise_tolerance > 0:
        nets, stabilised = _stabilise(scenario, dataset, val_mask, nets, fits, config)
    wall = time.perf_counter() - start
    policies = PolicySet.for_system(nets, sys_)
    binaries = verifier_binaries(sys_, nets) if config.count_binaries else []
    settings = {k: getattr(config, k) for k in VERIFIABLE_FIELDS}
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
            "pruned_weights": fit.pruned,
            "weights": fit.n_weights,
            "stabilised_neurons": []
            if stabilised is None
            else [list(n[1:]) for n in stabilised.neurons if n[0] == i],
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
                training_for_verification=settings,
                verifier_binaries=[b.to_dict() for b in binaries if i in b.agents],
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
        "verifier_binaries": [b.to_dict() for b in binaries],
        "stabilised": None if stabilised is None else stabilised.to_dict(),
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
