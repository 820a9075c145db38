"""Test helpers of the verifier tests."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np

import shield.verify.milp as milp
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
