"""The offline verifier: relative backprojection set over-approximations (RBPOAs) of agent pairs.

Rooms, from the ground up: :mod:`~shield.verify.uncertainty` (the noise model and regions),
:mod:`~shield.verify.bounds` and :mod:`~shield.verify.crown` (interval, LP and linear bounds),
:mod:`~shield.verify.milp` (the pair MILP) and :mod:`~shield.verify.pair_bounds` (its neuron
bounds), :mod:`~shield.verify.pieces` and :mod:`~shield.verify.search` (the per-direction MILPs),
:mod:`~shield.verify.cell_boxes`, :mod:`~shield.verify.cell_members`,
:mod:`~shield.verify.cell_leaves` and :mod:`~shield.verify.cells` (``method="cells"``),
:mod:`~shield.verify.cell_exact` (its exact leaves, ``method="leaves"``),
:mod:`~shield.verify.rbpua` (sampled under-approximations), :mod:`~shield.verify.results`
(what a pair's verification returns), :mod:`~shield.verify.cell_steps` (the cell and leaves
steps as jobs), :mod:`~shield.verify.rebar` (one pair: :func:`verify_pair`), and the run:
:mod:`~shield.verify.options`, :mod:`~shield.verify.inputs`, :mod:`~shield.verify.cache`,
:mod:`~shield.verify.backends` and :mod:`~shield.verify.run` (:func:`run_verification`).
It writes certificates (:mod:`shield.certificate`) and knows nothing of the runtime shield.
"""

from shield.verify.backends import BACKENDS, default_workers, verify_pairs
from shield.verify.cache import PairCache, pair_cache_key, verifier_source_hash
from shield.verify.inputs import parse_pairs
from shield.verify.options import VerifyOptions
from shield.verify.rebar import verify_pair, verify_system
from shield.verify.results import PairResult, StepResult
from shield.verify.run import PairOutcome, RunReport, run_verification

__all__ = [
    "BACKENDS",
    "PairCache",
    "PairOutcome",
    "PairResult",
    "RunReport",
    "StepResult",
    "VerifyOptions",
    "default_workers",
    "pair_cache_key",
    "parse_pairs",
    "run_verification",
    "verifier_source_hash",
    "verify_pair",
    "verify_pairs",
    "verify_system",
]
