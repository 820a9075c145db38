"""What a policy set will cost the verifier: its binaries, from the verifier's own bounds.

A MILP of :mod:`shield.verify.milp` needs one binary per *unstable* hidden neuron (pre-activation
bounds straddling zero) and per output that may be clipped to U. :func:`verifier_binaries` counts
them exactly as ``rebar verify`` sets up the first step of a pair
(:func:`shield.verify.rebar.step_bounds`: interval bounds over the measured states of the pair's
region, :func:`shield.verify.uncertainty.full_region`, then one sweep of LP bound tightening), so
``rebar train-bc`` can show the cost before a verification is run. It is torch-free.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from rebar_env.system import MultiAgentSystem
from shield.network import ReLUNetwork
from shield.verify.milp import PairModel
from shield.verify.rebar import step_bounds
from shield.verify.uncertainty import full_region

__all__ = [
    "PairBinaries",
    "Stabilised",
    "pair_neuron_bounds",
    "stabilise_neurons",
    "verifier_binaries",
]


@dataclass(frozen=True)
class PairBinaries:
    """The binaries of one pair's first-step MILP (the collision set as target).

    :param agents: the pair ``(i, j)``.
    :param interval: binaries with interval bounds only.
    :param binaries: binaries after the verifier's bound tightening (what its MILPs carry).
    :param unstable: per agent of the pair, its hidden neurons still unstable after tightening.
    :param hidden: per agent of the pair, its hidden neurons.
    """

    agents: tuple[int, int]
    interval: int
    binaries: int
    unstable: tuple[int, int]
    hidden: tuple[int, int]

    def to_dict(self) -> dict:
        """A JSON-ready mapping."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def verifier_binaries(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    pairs: Sequence[tuple[int, int]] | None = None,
) -> list[PairBinaries]:
    """The binaries ``rebar verify`` (default options) will need for each pair's first step.

    :param system: the system description.
    :param networks: one policy per agent.
    :param pairs: the pairs (default: every pair of the system).
    """
    target = (system.collision.H, system.collision.d)
    out = []
    for i, j in pairs if pairs is not None else system.pairs:
        region = full_region(system, i, j, target)
        if region is None:  # no state can reach the target: the verifier needs no MILP
            out.append(PairBinaries((i, j), 0, 0, (0, 0), _hidden(networks, i, j)))
            continue
        bounds, n_interval, _ = step_bounds(
            system, tuple(networks), i, j, target, region, False, True, 1
        )
        model = PairModel(system, networks, i, j, target, bounds, region=region)
        unstable = tuple(
            int(sum(np.sum((lo < 0.0) & (hi > 0.0)) for lo, hi in bounds[a][:-1])) for a in (i, j)
        )
        out.append(
            PairBinaries(
                (i, j),
                int(n_interval),
                int(model.n_binaries),
                unstable,  # type: ignore[arg-type]
                _hidden(networks, i, j),
            )  # fmt: skip
        )
    return out


def _hidden(networks: Sequence[ReLUNetwork], i: int, j: int) -> tuple[int, int]:
    return (sum(networks[i].hidden_sizes), sum(networks[j].hidden_sizes))


@dataclass(frozen=True)
class Stabilised:
    """What :func:`stabilise_neurons` did.

    :param neurons: the neurons made stable, ``(agent, hidden layer, neuron, "active" or
        "inactive", shift)``, in the order they were accepted.
    :param tried: candidates tried (accepted or not).
    :param val_before: per agent, validation MSE before the pass.
    :param val_after: per agent, after it.
    """

    neurons: tuple[tuple[int, int, int, str, float], ...]
    tried: int
    val_before: tuple[float, ...]
    val_after: tuple[float, ...]

    def to_dict(self) -> dict:
        """A JSON-ready mapping."""
        return {
            "neurons": [list(n) for n in self.neurons],
            "tried": self.tried,
            "val_before": list(self.val_before),
            "val_after": list(self.val_after),
        }


def pair_neuron_bounds(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    pairs: Sequence[tuple[int, int]],
) -> dict[tuple[int, int], dict[int, list[tuple[np.ndarray, np.ndarray]]]]:
    """Per pair, the verifier's first-step bounds of both its agents' hidden neurons (interval
    bounds, then its LP tightening, as :func:`verifier_binaries` counts them); a pair whose
    target no state can reach has no entry.

    :param system: the system description.
    :param networks: one policy per agent.
    :param pairs: the pairs.
    """
    target = (system.collision.H, system.collision.d)
    out = {}
    for i, j in pairs:
        region = full_region(system, i, j, target)
        if region is not None:
            bounds, _, _ = step_bounds(system, tuple(networks), i, j, target, region, False,
                                       True, 1)  # fmt: skip
            out[(i, j)] = {a: [(lo, hi) for lo, hi in bounds[a][:-1]] for a in (i, j)}
    return out


def _hull(per_pair: dict) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    """Per agent, the hull of its neuron bounds over its pairs."""
    out: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for layers_of in per_pair.values():
        for a, layers in layers_of.items():
            if a in out:
                layers = [(np.minimum(lo, l0), np.maximum(hi, h0))
                          for (lo, hi), (l0, h0) in zip(layers, out[a], strict=True)]  # fmt: skip
            out[a] = layers
    return out


def _mse(net: ReLUNetwork, x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean((net(x) - y) ** 2))


def refit_output(net: ReLUNetwork, x: np.ndarray, y: np.ndarray) -> ReLUNetwork:
    """The network with its output layer refitted by least squares on ``(x, y)`` (the hidden
    layers, and with them every neuron's bounds, unchanged); its zero weights stay zero, and so
    do the weights of neurons that are never active on ``x``."""
    if len(net.weights) < 2:
        return net
    h = np.maximum(net.pre_activations(x)[-2], 0.0)
    ws, bs = list(net.weights), list(net.biases)
    w, b = ws[-1].copy(), bs[-1].copy()
    live = np.any(h != 0.0, axis=0)  # a neuron dead on x keeps its weight (any fits as well)
    for r in range(w.shape[0]):
        keep = np.flatnonzero((w[r] != 0.0) & live)
        a = np.column_stack([h[:, keep], np.ones(len(h))])
        sol, *_ = np.linalg.lstsq(a, y[:, r], rcond=None)
        w[r, keep], b[r] = sol[:-1], sol[-1]
    ws[-1], bs[-1] = w, b
    return ReLUNetwork(tuple(ws), tuple(bs), source=net.source)


MOVE_MARGIN = 1e-2
"""Relative widening of a move of :func:`stabilise_neurons` (and 1e-4 of the neuron's range)."""
MAX_MOVES = 3
"""A neuron unstable again after this many moves (the others' moves shift its bounds) is left."""


def _shifted(net: ReLUNetwork, layer: int, k: int, lo: float, hi: float) -> tuple:
    """The network with neuron ``k`` of hidden ``layer`` moved to one side of zero over
    ``[lo, hi]``: raised by ``-lo`` (always active; the next layer's bias takes away what it
    adds wherever it was active, so the function changes only where it was not) if that is the
    smaller move, else lowered by ``hi`` (always inactive). The move is widened by
    :data:`MOVE_MARGIN`: the bounds tightened again after a move are not exactly the old ones
    shifted (the move changes the LP relaxation they come from)."""
    ws, bs = [w.copy() for w in net.weights], [b.copy() for b in net.biases]
    active = -lo <= hi
    delta = (-lo if active else hi) * (1.0 + MOVE_MARGIN) + MOVE_MARGIN * 1e-2 * (1.0 + hi - lo)
    if active:
        bs[layer][k] += delta
        bs[layer + 1] -= ws[layer + 1][:, k] * delta
    else:
        bs[layer][k] -= delta
    return ReLUNetwork(tuple(ws), tuple(bs), source=net.source), active, delta


def stabilise_neurons(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    val_data: Sequence[tuple[np.ndarray, np.ndarray]],
    tolerance: float,
    *,
    fit_data: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    pairs: Sequence[tuple[int, int]] | None = None,
    agents: Sequence[int] | None = None,
    max_tries: int = 1000,
) -> tuple[list[ReLUNetwork], Stabilised]:
    """A last tightening pass: make the verifier's unstable neurons stable by moving their bias,
    where it costs little imitation.

    The neurons unstable under the verifier's own first-step bounds (:func:`pair_neuron_bounds`)
    are tried cheapest first (the move times the size of the outgoing weights); each is moved to
    the side of zero nearer to its bounds (:func:`_shifted`) and kept if its agent's MSE on
    ``val_data`` stays within ``(1 + tolerance)`` of the MSE before the pass. After every kept
    move the bounds are computed again (a move shifts the later layers' bounds). Weights are not
    touched, so pruned weights stay zero; only biases change.

    :param system: the system description.
    :param networks: one policy per agent.
    :param val_data: per agent, held-out inputs (the network's own) and expert labels.
    :param tolerance: relative rise in each agent's validation MSE the pass may spend.
    :param pairs: the pairs whose bounds count (default: all).
    :param agents: the agents whose networks may change (default: all).
    :param max_tries: at most this many candidates.
    """
    nets = list(networks)
    pairs = list(system.pairs if pairs is None else pairs)
    agents = set(range(len(nets)) if agents is None else agents)
    before = tuple(_mse(n, x, y) for n, (x, y) in zip(nets, val_data, strict=True))
    current = list(before)
    done: list[tuple[int, int, int, str, float]] = []
    rejected: set[tuple[int, int, int]] = set()
    tries = 0
    per_pair = pair_neuron_bounds(system, nets, pairs)
    bounds = _hull(per_pair)
    while tries < max_tries:
        cands = []
        for a, layers in bounds.items():
            if a not in agents:
                continue
            for layer, (lo, hi) in enumerate(layers):
                w_out = np.abs(nets[a].weights[layer + 1]).sum(axis=0)
                for k in np.flatnonzero((lo < 0.0) & (hi > 0.0)):
                    if (a, layer, int(k)) not in rejected:
                        move = min(-lo[k], hi[k])
                        cands.append((move * w_out[k], a, layer, int(k)))
        if not cands:
            break
        kept = False
        for _, a, layer, k in sorted(cands):
            if tries >= max_tries:
                break
            tries += 1
            lo, hi = bounds[a][layer][0][k], bounds[a][layer][1][k]
            net, active, delta = _shifted(nets[a], layer, k, float(lo), float(hi))
            if fit_data is not None:
                net = refit_output(net, *fit_data[a])
            mse = _mse(net, *val_data[a])
            moves = sum(n[:3] == (a, layer, k) for n in done)
            if moves < MAX_MOVES and mse <= before[a] * (1.0 + tolerance):
                nets[a], current[a] = net, mse
                done.append((a, layer, k, "active" if active else "inactive", float(delta)))
                kept = True
                break
            rejected.add((a, layer, k))
        if not kept:
            break
        per_pair |= pair_neuron_bounds(system, nets, [p for p in pairs if a in p])
        bounds = _hull(per_pair)
    return nets, Stabilised(tuple(done), tries, before, tuple(current))
