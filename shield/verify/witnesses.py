"""The witnesses of a step: per direction, the best true member of the set the search found.

The MILPs' solutions are feasible points of the pair model, which meets its rows only up to
HiGHS's tolerances and bounds the policy input by the float32-widened noise radius; a point on
the boundary of the target (where every minimum lies) may fall just outside it when the real
policies are evaluated. So each candidate is moved first: the LP of its linear piece
(:class:`shield.verify.pieces.PieceSearch`) with the target shrunk by ``1e-5`` and the
measurement in the true ``eps`` box gives the best point of that piece for the direction, which
is then put exactly into X and into the ``eps`` noise box (a move of the LP's tolerance,
:func:`shield.certificate.witness.measurement_near`) and checked with the real policies
(:func:`shield.certificate.witness.is_member`).
Only checked members become witnesses; a direction without one gets ``None``. The logger
``shield.verify.witnesses`` says at ``DEBUG`` which candidates were refused and why.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate.witness import (
    Witness,
    is_member,
    measurement_near,
    member_refusal,
    witness_value,
)
from shield.network import ReLUNetwork
from shield.verify.milp import LayerBounds, PairModel
from shield.verify.pieces import PieceSearch
from shield.verify.uncertainty import Region

__all__ = ["TARGET_MARGIN", "from_model_point", "member_witness", "step_witnesses"]

TARGET_MARGIN = 1e-5
"""How far inside the target the pieces' LPs put a witness's next relative position."""
_TRIES = 3
"""Candidates tried per direction (the best ones for it), before giving up."""
_log = logging.getLogger(__name__)
"""At ``DEBUG``: every refused candidate and why (:func:`~shield.certificate.witness.
member_refusal`), and every direction left without a witness."""


def from_model_point(
    model: PairModel, x: NDArray[np.float64], direction: NDArray[np.float64]
) -> Witness:
    """The witness candidate of a model point: the true state put into X, each measurement into
    its ``eps`` box and X (the model's radius is wider by the float32 slack;
    :func:`~shield.certificate.witness.measurement_near`)."""
    system, n = model.system, model.system.n_agents
    s = np.clip(x[model.s].reshape(n, -1), system.x_low, system.x_high)
    ys = tuple(measurement_near(system, s, x[y].reshape(n, -1)) for y in model.y)
    return Witness(s, ys, witness_value(direction, s, model.i, model.j))


def step_witnesses(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    D: NDArray[np.float64],
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
    bounds: dict[int, LayerBounds],
    region: Region | None,
    points: Sequence[NDArray[np.float64]],
    *,
    next_state_in_domain: bool,
) -> list[Witness | None]:
    """The best checked member per direction, from the search's feasible ``points`` (module
    docstring).

    :param points: feasible points of the step's pair model (all columns), e.g. the MILPs'
        solutions.
    :return: one witness or ``None`` per row of ``D``.
    """
    if not len(points):
        return [None] * len(D)
    model = PairModel(system, networks, i, j, target, bounds, region=region,
                      next_state_in_domain=next_state_in_domain)  # fmt: skip
    searches = [("its piece's LP point", PieceSearch(model, TARGET_MARGIN, true_noise=True))]
    if next_state_in_domain:  # the margin inside X can empty a saturated piece (PieceSearch)
        searches.append(("its piece's LP point with the next states on X's sides",
                         PieceSearch(model, TARGET_MARGIN, true_noise=True, domain_margin=0.0)))
    cols = model.objective_columns()
    rel = np.array([x[cols[2:]] - x[cols[:2]] for x in points])  # (M, 2): p_j - p_i
    out: list[Witness | None] = []
    debug = _log.isEnabledFor(logging.DEBUG)
    for k, c in enumerate(D):
        found = None
        for m in np.argsort(rel @ c)[:_TRIES]:
            pattern = np.round(points[m][searches[0][1].binary])
            candidates = [(name, pieces.solve(pattern, c)[1]) for name, pieces in searches]
            for name, cand in [*candidates, ("the point itself", points[m])]:
                if cand is None:
                    if debug:
                        _log.debug("pair (%d, %d) direction %d, point %d: no %s (its piece's LP "
                                   "has no optimum)", i, j, k, m, name)  # fmt: skip
                    continue
                w = from_model_point(model, cand, c)
                why = member_refusal(system, networks, (i, j), w, target, next_state_in_domain)
                if why is None:
                    if found is None or w.value < found.value:
                        found = w
                    break
                if debug:
                    _log.debug("pair (%d, %d) direction %d, point %d, %s (value %.9g): refused, %s",
                               i, j, k, m, name, w.value, why)  # fmt: skip
            if found is not None:
                break
        if found is None and debug:
            _log.debug("pair (%d, %d) direction %d: no witness", i, j, k)
        out.append(found)
    return out


def member_witness(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    direction: NDArray[np.float64],
    state: NDArray[np.float64] | None,
    error: NDArray[np.float64] | None,
    target: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> Witness | None:
    """The witness of a member ``(state, error)`` of the cell search (one measurement
    ``clip(state + error, X)`` for both policies, which under independent measurements is each
    policy's), checked; ``None`` if there is none or it is not a member."""
    if state is None or error is None:
        return None
    y = measurement_near(system, state, system.clip_state(state + error))
    n_meas = 1 if system.measurement == "shared" else 2
    w = Witness(state, (y,) * n_meas, witness_value(direction, state, i, j))
    return w if is_member(system, networks, (i, j), w, target) else None
