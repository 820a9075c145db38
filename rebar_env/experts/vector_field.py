"""The vector-field obstacle-avoidance policy of Rober et al. (2022), used by ReBAR-MA.

For an obstacle at the origin, an agent at ``(x, y)`` moves with

    ux = clip(1 + 2 x / (x^2 + y^2), -1, 1)
    uy = clip(y / (x^2 + y^2) + sign(y) * 2 s / (1 + s)^2, -1, 1),   s = exp(-(0.5 x + 2)),

which carries agents from the left (``x < 0``) around the origin and on in ``+x``. The field is
written in coordinates centred on ``scenario.obstacle`` (the origin when there is none). It is the
field the paper's released 10-agent policies (``potential_field_10_agent_20``) were trained on:
their mean absolute error to it on uniform samples of the domain is about 0.01 per component.

For a single integrator the field is the velocity (``u = field / g``); for a double integrator the
agent tracks it as a target velocity (``u = (field - v) / dt``, clipped to U).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rebar_env.experts.base import Expert
from rebar_env.scenarios import Scenario

__all__ = ["VectorFieldExpert", "vector_field"]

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


class VectorFieldExpert(Expert):
    """Every agent follows the obstacle vector field at its own measured position.

    :param scenario: the scenario; ``scenario.obstacle`` is the obstacle centre (default origin).
    """

    name = "vector_field"

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        centre = (0.0, 0.0) if scenario.obstacle is None else scenario.obstacle
        self.obstacle = np.asarray(centre, dtype=np.float64).reshape(2)

    def _controls(self, agents: NDArray[np.intp], obs: NDArray[np.float64]) -> NDArray[np.float64]:
        states = self.states(obs)  # (B, M, N, 4)
        m = np.arange(agents.size)
        own = states[:, m, agents]  # (B, M, 4)
        target = vector_field(own[..., :2] - self.obstacle)
        lo, hi = self.velocity_box(agents, own[..., 2:])
        target = np.clip(target, lo, hi)
        return self.velocity_to_control(agents, target, own[..., 2:])
