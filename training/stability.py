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

__all__ = ["PairBinaries", "verifier_binaries"]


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
