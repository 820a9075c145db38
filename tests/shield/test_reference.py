"""Reproduce the reference RBPOAs (shared/reference/rbpoa-reference.json) and falsify them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rebar_env.geometry import Polygon
from rebar_env.scenarios import make_scenario
from shield.verify.rbpua import area_ratio, sample_states
from shield.verify.rebar import verify_pair
from shield.verify.search import IMPLIED_TOL

from .conftest import CASES, reference_case, reference_result
from .helpers import released_noise_bug
from .test_encoding import torch_policy

N_SAMPLES = 1_000_000


def test_scenarios_match_reference_setup(reference):
    """``make_scenario`` gives exactly the setup the reference offsets were computed with."""
    for name, umax in (("rvo-pair-si", 1.0), ("rvo-pair-di", 2.0)):
        s = make_scenario(name).system
        assert s.n_agents == 2 and s.measurement == "shared"
        np.testing.assert_array_equal(s.x_low, [[0, 0, -1, -1]] * 2)
        np.testing.assert_array_equal(s.x_high, [[10, 10, 1, 1]] * 2)
        np.testing.assert_array_equal(s.eps, [[0.5, 0.5, 0, 0]] * 2)
        np.testing.assert_array_equal(s.u_low, -umax * np.ones((2, 2)))
        np.testing.assert_array_equal(s.u_high, umax * np.ones((2, 2)))
        box = Polygon.box(1.0)
        np.testing.assert_array_equal(s.collision.H, box.H)
        np.testing.assert_array_equal(s.collision.d, box.d)
    eye, z = np.eye(2), np.zeros((2, 2))
    si = make_scenario("rvo-pair-si").system
    np.testing.assert_array_equal(si.A[0], np.block([[eye, z], [z, z]]))
    np.testing.assert_array_equal(si.B[0], np.vstack([eye, eye]))
    di = make_scenario("rvo-pair-di").system
    np.testing.assert_array_equal(di.A[0], np.block([[eye, eye], [z, eye]]))
    np.testing.assert_array_equal(di.B[0], np.vstack([0.5 * eye, eye]))
    for case in CASES:
        D = np.asarray(reference["cases"][case]["directions"])
        t = np.arange(20)
        want = np.stack([np.cos(np.pi * t / 20), np.sin(np.pi * t / 20)], 1)
        np.testing.assert_allclose(D[0::2], want, atol=2e-7)
        np.testing.assert_allclose(D[1::2], -want, atol=2e-7)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_reproduces_reference_offsets(reference, case):
    system, nets, D, ref_min = reference_case(reference, case)
    res = reference_result(reference, case)
    step = res.steps[0]
    prof = step.profile
    assert not step.empty and set(step.status) <= {"optimal", "implied"}
    off = np.array(step.offsets, dtype=float)
    err = off - ref_min
    # directions implied by their neighbours (no MILP) lie at most IMPLIED_TOL below the optimum
    implied = np.array([st == "implied" for st in step.status])
    assert implied.sum() >= 2  # these sets have vertices that several directions share
    assert np.all(err[implied] >= -IMPLIED_TOL - 1e-5)
    assert np.all(np.abs(err[~implied]) <= 1e-5)
    print(f"\n{case}: max |offset - reference| = {np.max(np.abs(err)):.2e}, "
          f"max (offset - reference) = {np.max(err):.2e}, binaries {prof.binaries_interval} -> "
          f"{prof.binaries}, obbt {prof.seconds_obbt:.2f} s, build {prof.seconds_build:.3f} s, "
          f"milp {np.sum(prof.seconds_milp):.1f} s (max {np.max(prof.seconds_milp):.1f} s)")
    assert np.max(np.abs(err)) <= 1e-3
    assert np.max(err) <= 1e-6  # never above the exact value: a smaller set would be unsound
    assert res.verified_safe is False  # these RBPOAs stick out of the collision box
    assert step.polygon is not None and step.polygon.contains_polygon(system.collision) is True


def falsify(system, nets, D, offsets, rng, n, *, next_state_in_domain, witnesses=(),
            target=None, batch=200_000):
    """Sample states + noise, step with numpy AND torch policies; count hits and violations.

    Per batch: 10% uniform in X, 70% with the relative position near the target, 20% (when
    witnesses are given) within 0.05 of a verifier witness (state ``s*``, measurement ``y*``) with
    noise near
    ``e* = y* - s*`` (clipped to the eps box): the worst cases of each facet, where a wrong
    offset is most likely to show. Every sample is a legal state of the system with a legal noise
    draw; ``y = clip(s + e, X)`` exactly as the environment measures.
    """
    target = target if target is not None else system.collision
    tnets = [torch_policy(net) for net in nets]
    C = np.asarray(D)
    o = np.array([-np.inf if v is None else v for v in offsets])
    wit = [w for w in witnesses if w is not None]
    hits = viol = 0
    kept = []
    for _ in range(n // batch):
        s = sample_states(system, 0, 1, batch, rng, near_fraction=0.9, target=target)
        e = rng.uniform(-1.0, 1.0, size=s.shape) * system.eps
        if wit:
            m = batch // 5
            pick = rng.integers(len(wit), size=m)
            s_star = np.stack([wit[k].state for k in pick])
            e_star = np.stack([wit[k].measurements[0] - wit[k].state for k in pick])
            s[:m] = system.clip_state(s_star + rng.uniform(-0.05, 0.05, size=s_star.shape))
            e[:m] = np.clip(e_star + rng.uniform(-0.05, 0.05, size=s_star.shape),
                             -system.eps, system.eps)
        y = system.clip_state(s + e).reshape(batch, -1)
        u_np = np.stack([nets[a](y) for a in (0, 1)], axis=1)
        with torch.no_grad():
            yt = torch.from_numpy(y)
            u_t = np.stack([tnets[a](yt).numpy() for a in (0, 1)], axis=1)
        np.testing.assert_allclose(u_np, u_t, atol=1e-9)
        for u in (u_np, u_t):
            nxt = system.step(s, u)
            hit = target.contains(nxt[:, 1, :2] - nxt[:, 0, :2])
            if next_state_in_domain:
                hit &= np.all(system.in_domain(nxt), axis=1)
            delta = s[hit, 1, :2] - s[hit, 0, :2]
            bad = np.any(delta @ C.T < o - 1e-9, axis=1)
            hits += int(hit.sum())
            viol += int(bad.sum())
        kept.append(delta)
    return hits // 2, viol, np.concatenate(kept)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_falsification_reference_rbpoa(reference, case):
    """No sampled state that collides next step lies outside the RBPOA; RBPOA >= RBPUA hull."""
    system, nets, D, _ = reference_case(reference, case)
    res = reference_result(reference, case)
    rng = np.random.default_rng(7)
    hits, viol, kept = falsify(
        system, nets, D, res.steps[0].offsets, rng, N_SAMPLES, next_state_in_domain=True,
        witnesses=res.steps[0].witnesses,
    )
    ratio = area_ratio(res.steps[0].polygon, kept)
    print(f"\n{case}: {N_SAMPLES} samples, {hits} collide next step, {viol} violations, "
          f"area(RBPOA)/area(RBPUA hull) = {ratio:.3f}")
    assert hits >= 10_000
    assert viol == 0
    assert ratio >= 1.0


@pytest.mark.slow
def test_falsification_catches_released_noise_bug(reference):
    """Offsets computed with noise in [0, eps] (the released code's bug) are violated by samples.

    8 of the reference directions keep the MILP count low; the same directions computed with
    the symmetric noise (the reference run) have no violation (test above). The samples are
    concentrated around the symmetric run's witnesses (its worst-case states and noise).
    """
    system, nets, D, ref_min = reference_case(reference, "single_integrator_epoch19")
    pick = np.unique(np.concatenate([np.arange(0, 40, 10), np.arange(1, 40, 10)]))
    with released_noise_bug():
        bug = verify_pair(system, nets, 0, 1, D[pick], next_state_in_domain=True)
    bug_off = np.array(bug.steps[0].offsets)
    rng = np.random.default_rng(11)
    exact = reference_result(reference, "single_integrator_epoch19").steps[0]
    hits, viol, _ = falsify(system, nets, D[pick], bug.steps[0].offsets, rng, N_SAMPLES,
                            next_state_in_domain=True, witnesses=[exact.witnesses[k] for k in pick])
    print(f"\nreleased-code noise [0, eps]: offsets minus exact = {bug_off - ref_min[pick]}; "
          f"{hits} colliding samples, {viol} outside the buggy RBPOA")
    assert np.any(bug_off > ref_min[pick] + 1e-3)  # the bug yields a smaller (wrong) set
    assert viol > 0
