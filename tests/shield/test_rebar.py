"""ReBAR edge cases: empty backprojection sets, time limits, multi-step RBPOAs, the verdict."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import Polygon, unit_directions
from rebar_env.system import MultiAgentSystem, single_integrator
from shield.certificate import offset_margin, polygon_from_offsets, step_verified_safe
from shield.errors import VerificationError
from shield.verify.rbpua import rbpua_samples
from shield.verify.rebar import verify_pair

from .conftest import reference_case
from .test_encoding import _random_nets


def _apart_system() -> MultiAgentSystem:
    """Agent 0 lives in x in [0, 2], agent 1 in x in [8, 10]: they can never meet in one step."""
    base = MultiAgentSystem.homogeneous(
        2, single_integrator(), u_max=1.0, position_low=0.0, position_high=10.0,
        velocity_max=1.0, eps=[0.5, 0.5, 0, 0],
    )  # fmt: skip
    x_low, x_high = base.x_low.copy(), base.x_high.copy()
    x_high[0, 0], x_low[1, 0] = 2.0, 8.0
    return MultiAgentSystem(
        base.A, base.B, base.c, base.u_low, base.u_high, x_low, x_high, base.eps, base.collision
    )


def test_infeasible_pair_is_empty_and_safe():
    system = _apart_system()
    nets = _random_nets(np.random.default_rng(0), system.joint_state_dim)
    res = verify_pair(system, nets, 0, 1, unit_directions(6), steps=2)
    for step in res.steps:
        assert step.empty
        assert step.status == ["infeasible"] * 6
        assert step.offsets == [None] * 6
        assert step.verified_safe and step.polygon is None
    assert res.verified_safe
    entry = res.entry().to_dict()
    assert entry["steps"][0]["offsets"] == [None] * 6 and entry["verified_safe"] is True


def test_verdict_logic():
    box = Polygon.box(1.0)
    D = unit_directions(8)
    inner = Polygon.box(0.5).support(D)
    outer = Polygon.box(1.5).support(D)
    assert step_verified_safe(box, D, list(inner), empty=False)
    assert not step_verified_safe(box, D, list(outer), empty=False)
    assert step_verified_safe(box, D, [None] * 8, empty=True)
    unbounded = list(inner)
    for k in (0, 1, 7):  # no bound at 0, 45 and 315 degrees: the set is unbounded towards +x
        unbounded[k] = None
    bounded = list(inner)
    bounded[0] = None  # the neighbours at +-45 degrees still bound it
    assert step_verified_safe(box, D, bounded, empty=False)
    assert not step_verified_safe(box, D, unbounded, empty=False)
    assert polygon_from_offsets(D, unbounded) is None
    assert offset_margin(0.0) > 0 and offset_margin(-3.0) == pytest.approx(4e-6)


def test_bad_inputs_name_the_field():
    system = _apart_system()
    nets = _random_nets(np.random.default_rng(0), system.joint_state_dim)
    with pytest.raises(ValueError, match="networks"):
        verify_pair(system, nets[:1], 0, 1, unit_directions(4))
    with pytest.raises(ValueError, match="agents"):
        verify_pair(system, nets, 1, 0, unit_directions(4))
    with pytest.raises(ValueError, match="directions"):
        verify_pair(system, nets, 0, 1, [[1.0, 0.0]])
    with pytest.raises(ValueError, match="steps"):
        verify_pair(system, nets, 0, 1, unit_directions(4), steps=0)
    wrong = _random_nets(np.random.default_rng(0), 5)
    with pytest.raises(ValueError, match="inputs"):
        verify_pair(system, wrong, 0, 1, unit_directions(4))
    assert issubclass(VerificationError, RuntimeError)


def test_time_limited_offsets_are_sound_but_looser(reference):
    """Stopped MILPs keep their dual bound: never above the exact offsets."""
    system, nets, D, ref_min = reference_case(reference, "single_integrator_epoch19")
    pick = [0, 1, 28, 29]
    res = verify_pair(system, nets, 0, 1, D[pick], next_state_in_domain=True, time_limit=0.02)
    step = res.steps[0]
    assert set(step.status) <= {"optimal", "time_limit"}
    assert "time_limit" in step.status
    for k, o in zip(pick, step.offsets, strict=True):
        assert o is None or o <= ref_min[k] + 1e-6
    print(f"\ntime-limited offsets {step.offsets} vs exact {ref_min[pick].tolist()}")


@pytest.mark.slow
def test_multi_step_rbpoas_grow_and_hold(reference):
    """3 steps on the single-integrator pair: each step's polygon contains the previous one
    (the one-step RBPOA contains the collision set, hence by induction), and sampled states that
    reach step k-1's polygon lie in step k's."""
    system, nets, _, _ = reference_case(reference, "single_integrator_epoch19")
    D = unit_directions(8)
    res = verify_pair(system, nets, 0, 1, D, steps=3, next_state_in_domain=True)
    polys = [st.polygon for st in res.steps]
    assert all(p is not None for p in polys)
    assert polys[0].contains_polygon(system.collision)
    for k in range(1, 3):
        assert polys[k].contains_polygon(polys[k - 1], tol=1e-6)
    rng = np.random.default_rng(5)
    for k in range(1, 3):
        pts = rbpua_samples(system, nets, 0, 1, 300_000, rng, target=polys[k - 1],
                            next_state_in_domain=True)
        assert len(pts) > 1000
        assert np.all(polys[k].contains(pts, tol=1e-9))
    print("\nmulti-step areas:", [round(p.area, 3) for p in polys],
          "seconds:", round(res.seconds, 1))


def test_pair_without_binaries_gets_its_lp_bound():
    """Policies that ignore their input give a model without binaries, which HiGHS solves as an
    LP (no MIP dual bound): the offsets must still be the exact support of the shifted box."""
    from shield.network import ReLUNetwork

    system = MultiAgentSystem.homogeneous(
        2, single_integrator(), u_max=1.0, position_low=0.0, position_high=10.0,
        velocity_max=1.0, eps=[0.5, 0.5, 0, 0],
    )  # fmt: skip
    n_in = system.joint_state_dim
    u = [np.array([0.3, -0.2]), np.array([-0.5, 0.1])]
    nets = [ReLUNetwork((np.zeros((3, n_in)), np.zeros((2, 3))), (np.ones(3), ua)) for ua in u]
    D = unit_directions(8)
    step = verify_pair(system, nets, 0, 1, D).steps[0]
    assert step.profile.binaries == 0
    # Δ' = Δ + u_1 - u_0 must lie in the unit box: the set is that box shifted by u_0 - u_1
    exact = ((system.collision.vertices + u[0] - u[1]) @ D.T).min(axis=0)
    off = np.array(step.offsets, float)
    assert np.all(off <= exact)
    np.testing.assert_allclose(off, exact, atol=1e-5)
