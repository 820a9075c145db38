"""The one check of controls given to the environment: real, finite numbers of the right shape.

``numpy`` casts too much on its own: a complex control loses its imaginary part, ``"1.5"`` is
parsed, and a Python int beyond float range raises ``OverflowError`` deep in a step (booleans
are numbers here, 0 and 1, as in numpy). :func:`as_controls` (the dict API:
:meth:`RebarParallelEnv.action_array`, the runtime shield's wrapper) and :func:`real_controls`
(arrays: :class:`BatchedCore`) refuse all of these with a ``ValueError`` naming the agent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["as_controls", "nonfinite_error", "real_controls"]


def real_controls(value: Any, where: str) -> NDArray[np.float64]:
    """``value`` as a float64 array, refusing anything but real numbers (ints, floats, bools).

    :param value: an array-like of controls.
    :param where: names it in the error (``"actions['agent_0']"``).
    :raises ValueError: complex, string or object values, or not an array at all.
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{where}: not a numeric array: {_short(value)}") from None
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{where}: controls must be real numbers, got {arr.dtype} {_short(value)}")
    return arr.astype(np.float64, copy=False)


def as_controls(
    actions: Mapping[str, Any],
    agents: Sequence[str],
    out: NDArray[np.float64] | None = None,
    finite: bool = True,
) -> NDArray[np.float64]:
    """The controls of an action dict as a finite float64 ``(len(agents), 2)`` array in agent
    order (written into ``out`` if given).

    On the common path (numpy float arrays) one dtype test per agent: the env's step speed is
    kept.

    :param actions: one control ``(2,)`` per agent.
    :param agents: the agents, in order.
    :param out: a ``(len(agents), 2)`` float64 buffer to fill.
    :param finite: test for NaN and inf here (``False``: the caller has a faster test, and raises
        :func:`nonfinite_error`).
    :raises ValueError: not a dict, a missing or unknown agent, a wrong shape, complex, string,
        or other non-real values, NaN or inf (naming the agent).
    """
    n = len(agents)
    if out is None:
        out = np.empty((n, 2))
    for i, agent in enumerate(agents):
        try:
            a = actions[agent]
        except (KeyError, TypeError, IndexError):
            _diagnose(actions, agents)
        if type(a) is not np.ndarray or a.dtype.kind not in "biuf":  # the common case: one test
            a = real_controls(a, f"actions[{agent!r}]")
        if a.shape != (2,):
            raise ValueError(f"actions[{agent!r}]: expected shape (2,), got {a.shape}")
        out[i] = a
    if len(actions) != n:
        _diagnose(actions, agents)
    if finite and not np.isfinite(out).all():
        raise nonfinite_error(out, agents)
    return out


def nonfinite_error(controls: NDArray[np.float64], agents: Sequence[str]) -> ValueError:
    """The error of controls ``(len(agents), 2)`` with a NaN or inf, naming the first agent."""
    k = int(np.argmax(~np.isfinite(controls).all(axis=1)))
    return ValueError(f"actions[{agents[k]!r}]: NaN or infinite control {controls[k].tolist()}")


def _diagnose(actions: Any, agents: Sequence[str]) -> None:
    """Raise the error of a refused action dict, naming the first bad agent."""
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions: expected a dict agent -> control, got {type(actions).__name__}")
    for agent in agents:
        if agent not in actions:
            raise ValueError(f"actions: no action for {agent}")
        a = real_controls(actions[agent], f"actions[{agent!r}]")
        if a.shape != (2,):
            raise ValueError(f"actions[{agent!r}]: expected shape (2,), got {a.shape}")
    extra = sorted(set(actions) - set(agents), key=str)
    raise ValueError(f"actions: unknown agent(s) {extra}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
