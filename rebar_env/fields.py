"""The vector field of Rober et al. (2022): pure maths on positions, shared by the scenarios
(which place goals where the noise-free field takes the agents) and the vector-field expert.

For an obstacle at the origin, an agent at ``(x, y)`` moves with

    ux = clip(1 + 2 x / (x^2 + y^2), -1, 1)
    uy = clip(y / (x^2 + y^2) + sign(y) * 2 s / (1 + s)^2, -1, 1),   s = exp(-(0.5 x + 2)),

which carries agents from the left (``x < 0``) around the origin and on in ``+x``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["field_positions", "vector_field"]

_R2_MIN = 1e-12


def vector_field(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The field at positions ``p`` (``(..., 2)``, relative to the obstacle), in ``[-1, 1]^2``.

    Finite everywhere: at the obstacle centre itself the field is ``(1, 0)``.

    :param p: positions relative to the obstacle centre.
    :return: ``(..., 2)`` velocities.
    """
    x, y = p[..., 0], p[..., 1]
    r2 = np.maximum(x * x + y * y, _R2_MIN)
    z = -(0.5 * x + 2.0)
    q = np.exp(-np.abs(z))  # s / (1 + s)^2 is even in z = log s: stable for any x
    bump = q / (1.0 + q) ** 2
    ux = np.clip(1.0 + 2.0 * x / r2, -1.0, 1.0)
    uy = np.clip(y / r2 + np.sign(y) * 2.0 * bump, -1.0, 1.0)
    return np.stack([ux, uy], axis=-1)


def field_positions(starts: NDArray[np.float64], steps: int) -> NDArray[np.float64]:
    """Where a noise-free single-integrator rollout of the field takes agents from ``starts``.

    :param starts: ``(N, 2)`` positions relative to the obstacle.
    :param steps: number of unit steps ``p' = p + field(p)``.
    """
    p = np.array(starts, dtype=np.float64)
    for _ in range(int(steps)):
        p = p + vector_field(p)
    return p
