"""The shield wrapper: flag mode reports, shield mode overrides, the guarantees hold in rollouts.

The certificate is computed here by the real verifier (HiGHS), with few directions and a short
time limit per MILP: looser than the exact RBPOA, but sound, which is all these tests rely on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import rebar_env
from shield.certificate import load_certificate
from shield.network import ReLUNetwork, load_network
from shield.runtime.wrapper import ShieldWrapper

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
POLICIES = SHARED / "reference" / "rebar-policies" / "single_integrator"


@pytest.fixture(scope="module")
def cert_path(si_certificate) -> Path:
    """The session's certificate of the paper's single-integrator pair (tests/conftest.py)."""
    return si_certificate


def _backup_actions(wrapper: ShieldWrapper, obs: dict) -> dict:
    system = wrapper.unwrapped.system
    return {
        a: system.clip_control(wrapper.backup[k](np.asarray(obs[a], dtype=np.float64))[None])[0]
        for k, a in enumerate(wrapper.possible_agents)
    }


def _random_start(rng: np.random.Generator) -> np.ndarray:
    """Starts all over the domain, many of them close together, so both outcomes occur."""
    x = np.zeros((2, 4))
    x[0, :2] = rng.uniform(1.0, 9.0, size=2)
    x[1, :2] = np.clip(x[0, :2] + rng.uniform(-4.0, 4.0, size=2), 0.0, 10.0)
    return x


def test_flag_mode_no_collision_after_a_certified_step(cert_path):
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si", max_steps=25), cert_path)
    rng = np.random.default_rng(0)
    steps = certified_steps = violations = collisions = 0
    episode = 0
    while steps < 10_000:
        obs, infos = env.reset(seed=episode, options={"initial_state": _random_start(rng)})
        episode += 1
        if infos["agent_0"]["cost"] > 0:
            continue  # the guarantee is for non-colliding starts
        certified = infos["agent_0"]["shield"]["certified"]
        while env.agents:
            obs, _, _, _, infos = env.step(_backup_actions(env, obs))
            steps += 1
            collided = infos["agent_0"]["cost"] > 0
            collisions += collided
            violations += certified and collided
            certified_steps += certified
            certified = infos["agent_0"]["shield"]["certified"]
            assert infos["agent_0"]["cost"] == infos["agent_1"]["cost"]
    assert violations == 0
    assert certified_steps > 1000, "the test needs many certified steps to mean anything"
    assert collisions > 0, "the starts should produce some (uncertified) collisions"


def test_shield_mode_random_learner_no_collision_after_a_guarded_step(cert_path):
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si", max_steps=25), cert_path, "shield")
    rng = np.random.default_rng(1)
    steps = guarded = violations = interventions = 0
    episode = 0
    while steps < 10_000:
        obs, infos = env.reset(seed=episode, options={"initial_state": _random_start(rng)})
        episode += 1
        if infos["agent_0"]["cost"] > 0:
            continue
        while env.agents:
            proposal = {a: rng.uniform(-1.0, 1.0, size=2) for a in env.agents}
            obs, _, _, _, infos = env.step(proposal)
            steps += 1
            info = infos["agent_0"]["shield"]
            interventions += info["shield_intervened"]
            if info["event"] is None:
                guarded += 1
                violations += infos["agent_0"]["cost"] > 0
            for a in env.possible_agents:
                sh = infos[a]["shield"]
                applied = sh["applied_action"]
                assert np.isclose(sh["correction_norm"], np.linalg.norm(applied - proposal[a]))
                if not sh["shield_intervened"]:
                    assert np.allclose(applied, np.clip(proposal[a], -1, 1))
    assert violations == 0
    assert guarded > 5000
    assert interventions > 100, "a random learner should be overridden often"


def test_final_info_has_episode_totals_and_penalty_applies(cert_path):
    plain = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, "shield")
    penal = ShieldWrapper(
        rebar_env.parallel_env("rvo-pair-si"), cert_path, "shield", intervention_penalty=3.0
    )
    rng_a, rng_b = np.random.default_rng(2), np.random.default_rng(2)
    plain.reset(seed=4)
    penal.reset(seed=4)
    while plain.agents:
        _, r1, _, _, i1 = plain.step({a: rng_a.uniform(-1, 1, 2) for a in plain.agents})
        _, r2, _, _, i2 = penal.step({a: rng_b.uniform(-1, 1, 2) for a in penal.agents})
        for a in r1:
            expected = r1[a] - (3.0 if i1[a]["shield"]["shield_intervened"] else 0.0)
            assert r2[a] == pytest.approx(expected)
    totals = i1["agent_0"]["shield_episode"]
    assert totals["steps"] == plain.unwrapped.max_steps or totals["steps"] > 0
    assert 0 <= totals["interventions"] <= totals["steps"]


def test_outside_domain_is_never_certified(cert_path):
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path)
    rng = np.random.default_rng(5)
    for seed in range(200):
        x = _random_start(rng)
        agent, axis = rng.integers(2), rng.integers(2)
        x[agent, axis] = rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 0.5) + (
            0.0 if rng.random() < 0.5 else 10.0
        )
        outside = x[agent, axis] < 0.0 or x[agent, axis] > 10.0
        _, infos = env.reset(seed=seed, options={"initial_state": x})
        assert infos[f"agent_{agent}"]["out_of_domain"] == outside
        if outside:
            sh = infos["agent_0"]["shield"]
            assert sh["outside_domain"] and not sh["certified"]


def test_mismatched_system_measurement_and_policies_are_refused(cert_path):
    with pytest.raises(ValueError, match="different system"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-di"), cert_path)
    with pytest.raises(ValueError, match="measurement"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si", measurement="independent"), cert_path)
    cert = load_certificate(cert_path)
    good = [load_network(p.path) for p in cert.policies]
    bad = ReLUNetwork(
        tuple(w * 1.01 for w in good[1].weights), good[1].biases, source="tampered.npz"
    )
    with pytest.raises(ValueError, match="agent 1"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, backup=[good[0], bad])
    with pytest.raises(ValueError, match="mode"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, mode="block")
    with pytest.raises(ValueError, match="horizon"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, horizon=2)


@pytest.mark.parametrize("mode, plan", [("flag", False), ("shield", False), ("shield", True)])
def test_wrapper_passes_parallel_api_test(cert_path, mode, plan):
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, mode,
                        stopping_plan=plan)  # fmt: skip
    parallel_api_test(env, num_cycles=100)


def test_rendering_draws_the_rbpoa_overlay(cert_path):
    plain = rebar_env.parallel_env("rvo-pair-si", render_mode="rgb_array")
    shielded = ShieldWrapper(
        rebar_env.parallel_env("rvo-pair-si", render_mode="rgb_array"), cert_path
    )
    plain.reset(seed=3)
    shielded.reset(seed=3)
    a, b = plain.render(), shielded.render()
    assert a.shape == b.shape and a.dtype == np.uint8
    assert np.any(a != b)


def test_certificate_check_api_on_a_real_certificate(cert_path):
    import shield

    cert = shield.load_certificate(cert_path)
    checker = shield.OnlineChecker.from_certificate(cert)
    system = cert.system
    rng = np.random.default_rng(7)
    y = rng.uniform(system.x_low, system.x_high, size=(3000, 2, 4)).reshape(3000, -1)
    exact = checker.check(y)
    highs = checker.check(y, backend="highs")
    assert exact.certified.shape == (3000, len(cert.pairs)) and cert.pairs == [(0, 1)]
    assert np.array_equal(exact.certified, highs.certified)
    assert 0.0 < exact.certified.mean() < 1.0
    single = checker.check(y[0])
    assert single.certified.shape == (1, 1) and single.certified[0, 0] == exact.certified[0, 0]


def test_tracking_the_domain_certifies_more_near_the_boundary_and_stays_sound(cert_path):
    """An agent gliding along a wall: the measurement's noise box often pokes out of X, but the
    previous step's exact prediction still proves the true state is inside."""

    def outside_rate(track: bool) -> tuple[float, int]:
        env = ShieldWrapper(
            rebar_env.parallel_env("rvo-pair-si", max_steps=8), cert_path, track_domain=track
        )
        flags, collisions_after_certified = [], 0
        for seed in range(150):
            x = np.zeros((2, 4))
            x[0, :2] = [0.95, 1.0]
            x[1, :2] = [8.0, 8.0]
            _, infos = env.reset(seed=seed, options={"initial_state": x})
            certified = infos["agent_0"]["shield"]["certified"]
            while env.agents:
                _, _, _, _, infos = env.step({"agent_0": [0.0, 1.0], "agent_1": [0.0, 0.0]})
                collisions_after_certified += certified and infos["agent_0"]["cost"] > 0
                certified = infos["agent_0"]["shield"]["certified"]
                flags.append(infos["agent_0"]["shield"]["outside_domain"])
        return float(np.mean(flags)), collisions_after_certified

    tracked, bad_tracked = outside_rate(True)
    untracked, bad_untracked = outside_rate(False)
    assert untracked > 0.02, "the setup should put the noise box over the wall often"
    assert tracked < 0.5 * untracked
    assert bad_tracked == bad_untracked == 0
