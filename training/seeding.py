"""Seeds for ``random``, numpy and torch, set in one place (CleanRL style)."""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["seed_everything", "spawn_seeds"]


def seed_everything(seed: int, deterministic_torch: bool = False) -> np.random.Generator:
    """Seed Python's ``random``, numpy's global state and torch; return a fresh numpy Generator.

    :param seed: a non-negative integer.
    :param deterministic_torch: also ask torch for deterministic algorithms (slower, CPU is
        deterministic anyway for the layers we use).
    :return: ``np.random.default_rng(seed)``, the generator library code should draw from.
    :raises ValueError: a negative or non-integer seed.
    """
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed: need a non-negative integer, got {seed!r}")
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic_torch:
        torch.use_deterministic_algorithms(True)
    return np.random.default_rng(seed)


def spawn_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent child seeds derived from ``seed`` (numpy ``SeedSequence``).

    :param seed: the parent seed.
    :param n: how many child seeds.
    """
    children = np.random.SeedSequence(int(seed)).spawn(int(n))
    return [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]
