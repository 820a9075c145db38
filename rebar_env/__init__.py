"""rebar-env: multi-agent linear systems with learned policies you can verify collision-free.

The world lives here: the system description (:class:`MultiAgentSystem`), the polygons
(:class:`Polygon`), the named scenarios (:data:`SCENARIOS`), the PettingZoo parallel environment
(:func:`parallel_env`), rendering and the scripted experts. Nothing here imports ``shield`` or
``training``.
"""

from rebar_env.core import BatchedCore, RewardConfig
from rebar_env.env import (
    ENV_IDS,
    ENVIRONMENTS,
    RebarParallelEnv,
    env,
    env_id,
    parallel_env,
    raw_env,
)
from rebar_env.geometry import Polygon, unit_directions
from rebar_env.gym_view import RebarGymEnv
from rebar_env.rendering import Renderer
from rebar_env.scenarios import SCENARIOS, Scenario, make_scenario
from rebar_env.system import (
    LinearDynamics,
    MultiAgentSystem,
    double_integrator,
    single_integrator,
)

__all__ = [
    "BatchedCore",
    "ENVIRONMENTS",
    "ENV_IDS",
    "LinearDynamics",
    "MultiAgentSystem",
    "Polygon",
    "RebarGymEnv",
    "RebarParallelEnv",
    "Renderer",
    "RewardConfig",
    "SCENARIOS",
    "Scenario",
    "double_integrator",
    "env",
    "env_fn",
    "env_id",
    "make_scenario",
    "parallel_env",
    "raw_env",
    "single_integrator",
    "unit_directions",
]
__version__ = "0.1.0"

env_fn = parallel_env
"""The PettingZoo-style environment factory (``env_fn(scenario=..., render_mode=...)``)."""
