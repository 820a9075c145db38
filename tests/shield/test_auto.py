"""``method="auto"``: exact where the MILPs finish; where they stop, the exact leaves, and the
cell bound where those do not close: the largest sound bound per direction."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import STATUSES, is_member
from shield.errors import InputError
from shield.network import ReLUNetwork
from shield.verify.options import AUTO_GIVE_UP, VerifyOptions
from shield.verify.rebar import verify_pair

from .test_cell_exact import _own_agent_nets as _mostly_own_nets
from .test_search import _small_nets

GAP = 1e-3


def _own_agent_nets(system, seed: int = 3) -> list[ReLUNetwork]:
    """Policies that read only their own agent's state (as the vector-field ones mostly do)."""
    rng = np.random.default_rng(seed)
    nets = []
    for a in range(2):
        W0 = np.zeros((6, system.joint_state_dim))
        W0[:, 4 * a : 4 * a + 4] = rng.normal(size=(6, 4)) * 0.5
        nets.append(ReLUNetwork((W0, rng.normal(size=(2, 6)) * 0.5),
                                (rng.normal(size=6), np.zeros(2))))  # fmt: skip
    return nets


def test_auto_is_exact_where_the_milps_finish():
    """Without a time limit given, auto's MILPs finish (30 s each at most): the milp result."""
    system = make_scenario("rvo-pair-si").system
    nets = _small_nets(np.random.default_rng(8), system.joint_state_dim)
    D = unit_directions(8)
    auto = verify_pair(system, nets, 0, 1, D, method="auto").steps[0]
    milp = verify_pair(system, nets, 0, 1, D, method="milp").steps[0]
    assert auto.status == milp.status and set(auto.status) <= {"optimal", "implied"}
    assert auto.offsets == milp.offsets


def test_auto_closes_the_stopped_directions_with_the_exact_leaves():
    """MILPs stopped at once: after AUTO_GIVE_UP of them the step's directions go to the exact
    leaves, which close every one to within 1e-3 of its witness and stay below the exact MILP
    offsets (sound, up to the two 1e-6 margins); the bar counts each direction once."""
    system = make_scenario("rvo-pair-si").system
    nets = _mostly_own_nets(5)
    D = unit_directions(8)
    exact = np.array(verify_pair(system, nets, 0, 1, D, method="milp").steps[0].offsets)
    ticks: list[int] = []
    auto = verify_pair(system, nets, 0, 1, D, method="auto", time_limit=1e-4,
                       auto_leaves_seconds=60.0, progress=ticks.append).steps[0]  # fmt: skip
    assert sum(ticks) == len(D) and len(ticks) > AUTO_GIVE_UP
    assert auto.status == ["cell_bound"] * len(D)
    off = np.array(auto.offsets)
    assert np.all(off <= exact + 2e-6), off - exact
    assert np.all(off >= exact - GAP - 1e-5), off - exact
    witness = np.array([w.value for w in auto.witnesses])
    assert np.all(witness >= exact - 1e-6) and np.all(witness - off <= GAP)


def test_auto_takes_the_larger_sound_bound_where_milps_stop():
    """MILPs stopped at once and exact leaves with no time to close: after AUTO_GIVE_UP MILPs
    the step is bounded by the leaves, which give up, and the cells too; every offset is sound
    (at most the exact one), at least the stopped MILP's, its status says which bound it is,
    and every witness is a true member."""
    system = make_scenario("rvo-pair-si").system
    nets = _own_agent_nets(system)
    D = unit_directions(8)
    exact = verify_pair(system, nets, 0, 1, D, method="milp").steps[0]
    stopped = verify_pair(system, nets, 0, 1, D, method="milp", time_limit=1e-4).steps[0]
    ticks: list[int] = []
    auto = verify_pair(system, nets, 0, 1, D, method="auto", time_limit=1e-4,
                       auto_leaves_seconds=1e-3, auto_cells_seconds=3.0,
                       progress=ticks.append).steps[0]  # fmt: skip
    assert set(stopped.status) == {"time_limit"}
    assert sum(ticks) == len(D)
    assert "cell_bound" in auto.status and set(auto.status) <= set(STATUSES)
    # the search gave up after AUTO_GIVE_UP stopped MILPs (one process): the others never ran
    assert sum(t > 0 for t in auto.profile.seconds_milp) == AUTO_GIVE_UP
    for k in range(len(D)):
        a, e = auto.offsets[k], exact.offsets[k]
        assert a is not None and a <= e + 1e-6  # sound
        s = stopped.offsets[k]
        assert s is None or a >= s - 1e-9  # the larger of the two
        assert (auto.status[k] == "cell_bound") == (s is None or a > s)
        w = auto.witnesses[k]
        if w is not None:
            assert is_member(system, nets, (0, 1), w, (system.collision.H, system.collision.d))
            assert w.value >= a - 1e-9


def test_auto_is_the_default_of_a_run_and_recorded():
    opts = VerifyOptions()
    assert opts.method == "auto"
    extra = opts.extra_options()
    assert extra["method"] == "auto" and extra["auto_milp_seconds"] > 0
    assert "time limit" in extra["auto_leaves_seconds"] and extra["leaves_gap"] == GAP
    assert VerifyOptions(method="milp").extra_options()["method"] == "milp"
    with pytest.raises(InputError, match="auto_cells_seconds"):
        system = make_scenario("rvo-pair-si").system
        nets = _small_nets(np.random.default_rng(8), system.joint_state_dim)
        verify_pair(system, nets, 0, 1, unit_directions(4), method="auto", auto_cells_seconds=0)
    with pytest.raises(InputError, match="auto_leaves_seconds"):
        verify_pair(system, nets, 0, 1, unit_directions(4), method="auto",
                    auto_leaves_seconds=-1.0)  # fmt: skip
