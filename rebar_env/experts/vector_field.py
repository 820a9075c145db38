"""The vector-field obstacle-avoidance policy of Rober et al. (2022), used by ReBAR-MA.

The field itself (:func:`rebar_env.fields.vector_field`) carries agents from the left around the
obstacle and on in ``+x``; the expert evaluates it in coordinates centred on
``scenario.obstacle`` (the origin when there is none). It is the field the paper's released
10-agent policies (``potential_field_10_agent_20``) were trained on: their mean absolute error to
it on uniform samples of the domain is about 0.01 per component.

For a single integrator the field is the velocity (``u = field / g``); for a double integrator the
agent tracks it as a target velocity (``u = (field - v) / dt``, clipped to U).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rebar_env.experts.base import Expert
from rebar_env.fields import vector_field
from rebar_env.scenarios import Scenario

__all__ = ["VectorFieldExpert", "vector_field"]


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
