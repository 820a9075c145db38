"""Shared material for the verifier tests: the reference RBPOAs and cached verifier runs.

The two reference reproductions are the expensive part of the suite (about a minute each with
HiGHS); they are computed once per session and reused by the reproduction, falsification and
tightness tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rebar_env.scenarios import make_scenario
from shield.network import load_network
from shield.verify.rebar import verify_pair
from shield.verify.results import PairResult

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
REFERENCE = SHARED / "reference"
REFERENCE_JSON = REFERENCE / "rbpoa-reference.json"
CASES = {
    "single_integrator_epoch19": "rvo-pair-si",
    "double_integrator_epoch15": "rvo-pair-di",
}


def _need_reference() -> dict:
    if not REFERENCE_JSON.is_file():
        pytest.skip(f"shared reference material not found at {REFERENCE_JSON} (clone beside it)")
    return json.loads(REFERENCE_JSON.read_text())


@pytest.fixture(scope="session")
def reference() -> dict:
    """The parsed ``rbpoa-reference.json``."""
    return _need_reference()


def reference_case(reference: dict, case: str):
    """``(system, networks, directions, reference minima)`` of a reference case."""
    c = reference["cases"][case]
    system = make_scenario(CASES[case]).system
    nets = [load_network(REFERENCE / p, input_dim=system.joint_state_dim) for p in c["policies"]]
    return system, nets, np.asarray(c["directions"], dtype=float), np.asarray(c["min"], float)


_CACHE: dict[str, PairResult] = {}


def reference_result(reference: dict, case: str) -> PairResult:
    """The verifier's one-step RBPOA of a reference case (reference setup, MILPs over two
    processes), cached per session."""
    if case not in _CACHE:
        system, nets, D, _ = reference_case(reference, case)
        _CACHE[case] = verify_pair(system, nets, 0, 1, D, next_state_in_domain=True, workers=2)
    return _CACHE[case]
