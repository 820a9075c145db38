"""Scripted experts: the policies behavior cloning imitates and rollouts compare against.

``make_expert(name, scenario)`` builds one; :data:`EXPERTS` lists the names:

- ``"rvo"``: Reciprocal Velocity Obstacles (van den Berg et al., 2008), goal-directed with
  reciprocal collision avoidance (:class:`RVOExpert`).
- ``"vector_field"``: the obstacle vector field of Rober et al. (2022) used for the paper's 10-agent
  policies (:class:`VectorFieldExpert`).

An expert is a deterministic callable ``expert(obs) -> controls``: ``obs`` is ``(B, N, D)`` (agent
``i``'s observation ``obs[:, i]``, the measured joint state, ``D = N * 4``) or ``(N, D)``; the
result is ``(B, N, 2)`` (``(N, 2)``) inside the control limits, zero for static agents.
``expert.agent_policy(i)`` gives agent ``i`` alone as a ``(B, D) -> (B, 2)`` policy.
"""

from __future__ import annotations

from typing import Any

from rebar_env.experts.base import Expert, IntegratorModel, detect_integrators
from rebar_env.experts.rvo import RVOExpert
from rebar_env.experts.vector_field import VectorFieldExpert, vector_field
from rebar_env.scenarios import Scenario

__all__ = [
    "EXPERTS",
    "Expert",
    "IntegratorModel",
    "RVOExpert",
    "VectorFieldExpert",
    "detect_integrators",
    "make_expert",
    "vector_field",
]

_REGISTRY: dict[str, type[Expert]] = {"rvo": RVOExpert, "vector_field": VectorFieldExpert}

EXPERTS: tuple[str, ...] = tuple(_REGISTRY)
"""The registered expert names."""


def make_expert(name: str, scenario: Scenario, **options: Any) -> Expert:
    """Build the expert ``name`` for ``scenario``.

    :param name: one of :data:`EXPERTS` (``scenario.expert`` names the one that solves it).
    :param scenario: the scenario to play.
    :param options: expert-specific settings (e.g. ``weight``, ``margin``, ``grid`` for RVO).
    :raises ValueError: unknown name or option.
    """
    if name not in _REGISTRY:
        raise ValueError(f"expert: unknown name {name!r}; known: {', '.join(EXPERTS)}")
    try:
        return _REGISTRY[name](scenario, **options)
    except TypeError as err:
        raise ValueError(f"expert {name!r}: bad option ({err})") from None
