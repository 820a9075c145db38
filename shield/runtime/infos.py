"""The shield's per-agent infos in the flat, tensor-friendly form (``info_format="flat"``).

Libraries that stack infos into arrays or tensors (RLlib, AgileRL, skrl and others batch what an
env returns) cannot stack the nested ``info[agent]["shield"]`` dict: its event is ``None`` or a
string and its list of uncertified pairs changes length. The flat form puts one key per field
into ``info[agent]``, each prefixed ``shield_``, with only numbers, bools and fixed-shape numpy
arrays, and the **same keys and dtypes on every step, reset included, in both modes**:

==================================  =============  =============================================
key                                 type           meaning
==================================  =============  =============================================
``shield_certified``                bool           all of the agent's pairs certified this step
``shield_outside_domain``           bool           the true state is not known to be in X
``shield_uncertified_pairs``        int            how many of the agent's pairs are uncertified
``shield_uncertified_with``         bool ``(N,)``  entry ``k``: the pair with agent ``k`` is
                                                   uncertified (the agent's own entry is False)
``shield_latency_us``               float          the online check, microseconds
``shield_intervened``               bool           the applied action is not the proposal
``shield_event``                    int            the step's event, a code of :data:`EVENT_CODES`
``shield_correction_norm``          float          ``|applied - proposed|``
``shield_proposed_action``          float ``(2,)`` the action the learner gave
``shield_applied_action``           float ``(2,)`` the action the wrapper passed to the env
``shield_episode_<total>``          int            the episode's running totals (below)
``shield_last_episode_<total>``     int            the previous episode's totals (below)
==================================  =============  =============================================

The totals (:data:`EPISODE_TOTALS`: steps, interventions, agent_interventions, certified_steps,
one count per event, collisions) are the episode's so far on every step (zero at reset, where
``certified_steps`` already counts the start's check), so the
final step of an episode (where those libraries look, e.g. an RLlib callback's
``on_episode_end`` or the last infos of a rollout) holds the episode's totals; they are the
values the nested form puts in ``info[agent]["shield_episode"]`` on the final step.
``shield_last_episode_<total>`` holds the totals of the episode before the last reset (zeros
until one had a step), on every step: vector envs that reset a finished env at once and return
the reset's infos in place of the final ones (AgileRL's) still hand over the finished episode's
totals, in the reset's infos.

At reset, and on every step in ``flag`` mode, no decision is taken: the event is
``"no_decision"`` (code 0), ``shield_intervened`` is False and the correction 0; at reset both
actions are zeros, in flag mode both are the action given (the env clips it to U as always).
In ``shield`` mode the event is ``"guarded"`` (the nested form's ``None``) or one of
:data:`shield.runtime.wrapper.EVENTS`. The env's own entries (``cost``, ``state``,
``goal_reached``, ``collided``, ``out_of_domain``) stay as they are; they are flat already.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "EPISODE_TOTALS",
    "EVENT_CODES",
    "EVENT_NAMES",
    "INFO_FORMATS",
    "event_code",
    "flat_info_spec",
]

INFO_FORMATS = ("nested", "flat")
"""The values of ``ShieldWrapper(info_format=...)``; ``"nested"`` is the default."""

EVENT_NAMES: tuple[str, ...] = (
    "no_decision",
    "guarded",
    "next_step_safe",
    "no_safe_action",
    "outside_domain",
    "stopping_plan",
)
"""``shield_event``'s names, indexed by code: ``EVENT_NAMES[info["shield_event"]]``."""

EVENT_CODES: dict[str, int] = {name: code for code, name in enumerate(EVENT_NAMES)}
"""``shield_event``'s codes by name: ``"no_decision"`` 0 (reset, flag mode), ``"guarded"`` 1
(a shield-mode step whose nested event is ``None``), then the events of the nested form."""

EPISODE_TOTALS: tuple[str, ...] = (
    "steps",
    "interventions",
    "agent_interventions",
    "certified_steps",
    "next_step_safe",
    "no_safe_action",
    "outside_domain",
    "stopping_plan",
    "collisions",
)
"""The totals in ``shield_episode_<name>`` (and in the nested form's ``shield_episode``)."""


def event_code(event: str | None) -> int:
    """The code of a nested-form event: ``None`` (a guarded step) is ``"guarded"``.

    :param event: ``None`` or one of :data:`shield.runtime.wrapper.EVENTS`.
    :return: its code in :data:`EVENT_CODES`.
    """
    return EVENT_CODES["guarded" if event is None else event]


def flat_info_spec(n_agents: int) -> dict[str, tuple[type, tuple[int, ...]]]:
    """The keys the flat form adds to each agent's info, with their Python or numpy type and
    shape (``()`` for a scalar), in the order they are written: what a buffer needs to hold them.

    :param n_agents: the env's number of agents ``N``.
    """
    spec: dict[str, tuple[type, tuple[int, ...]]] = {
        "shield_certified": (bool, ()),
        "shield_outside_domain": (bool, ()),
        "shield_uncertified_pairs": (int, ()),
        "shield_uncertified_with": (np.ndarray, (n_agents,)),
        "shield_latency_us": (float, ()),
        "shield_intervened": (bool, ()),
        "shield_event": (int, ()),
        "shield_correction_norm": (float, ()),
        "shield_proposed_action": (np.ndarray, (2,)),
        "shield_applied_action": (np.ndarray, (2,)),
    }
    for name in EPISODE_TOTALS:
        spec[f"shield_episode_{name}"] = (int, ())
    for name in EPISODE_TOTALS:
        spec[f"shield_last_episode_{name}"] = (int, ())
    return spec


def write_flat(
    infos: dict[str, dict[str, Any]],
    agents: list[str],
    uncertified: NDArray[np.bool_],
    outside: bool,
    latency_us: float,
    intervened: list[bool],
    event: int,
    norms: list[float],
    proposed: NDArray[np.float64],
    applied: NDArray[np.float64],
    totals: dict[str, int],
    last_totals: dict[str, int],
) -> dict[str, dict[str, Any]]:
    """Write the flat keys into ``infos`` (in place, and returned); fresh arrays every step.

    :param uncertified: ``(N, N)`` bool, ``[i, k]``: the pair of agents ``i`` and ``k`` is
        uncertified (symmetric, False on the diagonal).
    :param proposed: ``(N, 2)``; ``applied`` likewise.
    :param totals: the episode's running totals by :data:`EPISODE_TOTALS` name.
    :param last_totals: the previous episode's totals, likewise.
    """
    counts = uncertified.sum(axis=1).tolist()
    episode = {f"shield_episode_{name}": int(totals[name]) for name in EPISODE_TOTALS}
    episode.update(
        {f"shield_last_episode_{name}": int(last_totals[name]) for name in EPISODE_TOTALS}
    )
    for k, a in enumerate(agents):
        info = infos.get(a)
        if info is None:
            continue
        info["shield_certified"] = counts[k] == 0
        info["shield_outside_domain"] = outside
        info["shield_uncertified_pairs"] = counts[k]
        info["shield_uncertified_with"] = uncertified[k].copy()
        info["shield_latency_us"] = latency_us
        info["shield_intervened"] = intervened[k]
        info["shield_event"] = event
        info["shield_correction_norm"] = norms[k]
        info["shield_proposed_action"] = proposed[k].copy()
        info["shield_applied_action"] = applied[k].copy()
        info.update(episode)
    return infos
