"""rebar-env: multi-agent linear systems with learned policies you can verify collision-free.

The world lives here: the system description (:class:`MultiAgentSystem`), the polygons
(:class:`Polygon`), the named scenarios (:data:`SCENARIOS`), the PettingZoo parallel environment
(:func:`parallel_env`), rendering and the scripted experts. Nothing here imports ``shield`` or
``training``.
"""

from rebar_env.geometry import Polygon, unit_directions
from rebar_env.scenarios import SCENARIOS, Scenario, make_scenario
from rebar_env.system import (
    LinearDynamics,
    MultiAgentSystem,
    double_integrator,
    single_integrator,
)

__all__ = [
    "LinearDynamics",
    "MultiAgentSystem",
    "Polygon",
    "SCENARIOS",
    "Scenario",
    "double_integrator",
    "make_scenario",
    "single_integrator",
    "unit_directions",
]
__version__ = "0.1.0"
