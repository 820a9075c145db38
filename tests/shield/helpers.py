"""Test helpers of the verifier tests."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

import rebar_env
import shield.verify.milp as milp
from rebar_env import Polygon, unit_directions
from shield.certificate import (
    PairEntry,
    StepEntry,
    build_certificate,
    step_verified_safe,
    write_certificate,
)
from shield.network import ReLUNetwork, save_network
from shield.verify.uncertainty import noise_radius


@contextlib.contextmanager
def released_noise_bug() -> Iterator[None]:
    """Inside this block, the pair model (in this process) bounds the measurement noise to
    ``[0, eps]`` like the paper's released code, instead of ``[-eps, eps]``: unsound on purpose,
    to show that the falsification tests can fail. Serial verification only (worker processes
    import the unpatched model)."""
    honest = milp.noise_bounds

    def one_sided(system):
        r = noise_radius(system)
        return np.zeros_like(r), r

    milp.noise_bounds = one_sided
    try:
        yield
    finally:
        milp.noise_bounds = honest


def box_certificate(folder: Path, n_agents: int, radius: float) -> Path:
    """Box RBPOAs for every pair of ``circle-swap`` and braking, slightly random backups.

    Not a verified certificate: only the shield's bookkeeping is compared here.
    """
    system = rebar_env.make_scenario("circle-swap", n_agents=n_agents).system
    rng = np.random.default_rng(3)
    d_in = system.joint_state_dim
    nets, paths = [], []
    for a in range(n_agents):
        # brake (u = -v, as relu(v) - relu(-v)) plus a little of 8 random units
        w1, w2 = rng.normal(size=(12, d_in)) * 0.3, rng.normal(size=(2, 12)) * 0.05
        w1[:4] = 0.0
        w1[[0, 1, 2, 3], [4 * a + 2, 4 * a + 2, 4 * a + 3, 4 * a + 3]] = (1.0, -1.0, 1.0, -1.0)
        w2[:, :4] = ((-1.0, 1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 1.0))
        net = ReLUNetwork((w1, w2), (np.zeros(12), np.zeros(2)))
        paths.append(str(save_network(net, folder / f"agent_{a}.npz")))
        nets.append(net)
    dirs = unit_directions(16)
    offs = Polygon.box(radius).support(dirs).tolist()
    safe = step_verified_safe(system.collision, dirs, offs, False)
    step = StepEntry(dirs, tuple(offs), False, ("optimal",) * len(dirs), safe)
    pairs = [PairEntry((i, j), (step,), 0.0, safe) for i, j in system.pairs]
    out = folder / "certificate.json"
    write_certificate(out, build_certificate(system, nets, paths, dirs, pairs))
    return out
