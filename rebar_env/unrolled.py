"""The dict API's per-agent Python, written out for the env's own agents.

A PettingZoo step takes one dict keyed by agent and returns five. Read and built with loops
(``dict(zip(...))``, a comprehension over the agents, iteration over numpy rows) they cost
several times what the same code costs written out with literal keys and indices, and at two
agents that was most of the dict API's time. So, as ``collections.namedtuple`` and
``dataclasses`` do, these functions write the source of one function for a given list of agents
and compile it once per environment:

* :func:`control_gatherer`: the controls of an action dict into the env's ``(N, 2)`` buffer, on
  the common path (a numpy array of real numbers and shape ``(2,)`` per agent, no other keys);
  anything else is left to :func:`rebar_env.actions.as_controls`, which accepts or refuses it;
* :func:`dict_builder`: the observations, rewards, terminations, truncations and infos from a
  step's arrays. Every value is a new object: each agent's observation is its own row of the
  step's observation array (never written again), each info's ``state`` a row of a copy of the
  true state, the flags Python bools and the rewards floats.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["INFO_KEYS", "control_gatherer", "dict_builder"]

_UNROLL_TESTS = 8
"""Up to this many agents the gather tests each value in Python; beyond, ``numpy.array``."""

INFO_KEYS = ("cost", "state", "goal_reached", "collided", "out_of_domain")
"""The keys of every agent's info, in order."""


def _literals(agents: Sequence[str]) -> list[str]:
    """The agents' names as Python literals (``repr`` of a ``str``: safe to write into source)."""
    names = list(agents)
    if any(type(a) is not str for a in names):
        raise ValueError("agents: every agent name must be a str")
    return [repr(a) for a in names]


def _compile(source: str, name: str, title: str, env: dict[str, Any]) -> Callable[..., Any]:
    namespace = dict(env)
    exec(compile(source, f"<rebar_env {title}>", "exec"), namespace)  # noqa: S102
    return namespace[name]


def control_gatherer(agents: Sequence[str]) -> Callable[[Any, Any], bool]:
    """A function ``gather(actions, out) -> bool`` for these agents.

    It writes ``actions[agent]`` into row ``i`` of ``out`` (an ``(N, 2)`` float64 array) and
    returns ``True`` when ``actions`` has exactly these keys and every value is a numpy array of
    shape ``(2,)`` with a real dtype (bool, int, float; with more than eight agents, anything
    ``numpy.array`` stacks into real numbers of shape ``(N, 2)``: what
    :func:`~rebar_env.actions.as_controls` accepts too); otherwise it returns ``False`` and
    writes nothing (the caller then runs :func:`rebar_env.actions.as_controls`, which writes
    every row or raises). NaN and inf are not tested here.

    :param agents: the agent names, in agent order.
    """
    keys = _literals(agents)
    n = len(keys)
    if n > _UNROLL_TESTS:  # many agents: numpy gathers and tests them at once
        values = ", ".join(f"actions[{key}]" for key in keys)
        source = (
            "def gather(actions, out):\n"
            "    try:\n"
            f"        arr = array([{values}])\n"
            f"        if len(actions) != {n}:\n"
            "            return False\n"
            "    except Exception:\n"
            "        return False\n"
            f"    if arr.shape != ({n}, 2) or arr.dtype.kind not in REAL:\n"
            "        return False\n"
            "    out[...] = arr\n"
            "    return True\n"
        )
    else:
        reads = "\n".join(f"        a{i} = actions[{key}]" for i, key in enumerate(keys))
        tests = " and ".join(
            f"type(a{i}) is nd and a{i}.shape == (2,) and a{i}.dtype.kind in REAL"
            for i in range(n)
        )
        writes = "\n".join(f"    out[{i}] = a{i}" for i in range(n))
        source = (
            "def gather(actions, out):\n"
            "    try:\n"
            f"{reads}\n"
            f"        if len(actions) != {n}:\n"
            "            return False\n"
            "    except Exception:\n"
            "        return False\n"
            f"    if not ({tests}):\n"
            "        return False\n"
            f"{writes}\n"
            "    return True\n"
        )
    env = {"nd": np.ndarray, "array": np.array, "REAL": "biuf"}
    return _compile(source, "gather", f"control gather of {n} agents", env)


def dict_builder(agents: Sequence[str]) -> Callable[..., tuple[Any, ...]]:
    """A function ``build(obs, rewards, flags, states)`` for these agents.

    :param agents: the agent names, in agent order (the env's ``possible_agents``).
    :return: ``build(obs, rewards, flags, states) -> (observations, rewards, terminations,
        truncations, infos)`` where ``obs`` is the step's ``(N, D)`` observation array (its rows
        are handed out), ``rewards`` a list of ``N`` floats, ``flags`` the list ``[terminated,
        truncated, goal_reached (N), collided (N), out_of_domain (N)]`` and ``states`` a fresh
        ``(N, 4)`` array of true states (its rows are handed out).
    """
    keys = _literals(agents)
    n = len(keys)
    obs = ", ".join(f"{key}: obs[{i}]" for i, key in enumerate(keys))
    rew = ", ".join(f"{key}: rewards[{i}]" for i, key in enumerate(keys))
    term = ", ".join(f"{key}: t" for key in keys)
    trunc = ", ".join(f"{key}: tr" for key in keys)
    infos = ", ".join(
        f"{key}: {{'cost': 1.0 if flags[{2 + n + i}] else 0.0, 'state': states[{i}], "
        f"'goal_reached': flags[{2 + i}], 'collided': flags[{2 + n + i}], "
        f"'out_of_domain': flags[{2 + 2 * n + i}]}}"
        for i, key in enumerate(keys)
    )
    source = (
        "def build(obs, rewards, flags, states):\n"
        "    t, tr = flags[0], flags[1]\n"
        f"    return ({{{obs}}}, {{{rew}}}, {{{term}}}, {{{trunc}}}, {{{infos}}})\n"
    )
    return _compile(source, "build", f"step dicts of {n} agents", {})
