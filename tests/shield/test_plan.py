"""Stopping plans (:mod:`shield.runtime.plan`): the estimate contains the true state, a plan the
check calls safe is safe for every sampled true state, the MILP finds plans where braking fails,
plans carry over from step to step, and the shield with them never lets a learner collide."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rebar_env
from rebar_env.system import POSITION
from shield.runtime.plan import PLAN_MARGIN, REST_STEPS, STOP_TOL, StateBox, StoppingPlanner
from shield.runtime.wrapper import ShieldWrapper
from tests.shield.helpers import box_certificate
from training.episodes import episode_seeds, run_episodes
from training.learners import GreedyPolicy


def _true_states(rng, lo, hi, n):
    return rng.uniform(lo, hi, (n, *lo.shape))


def _collides(system, x) -> np.ndarray:
    return system.in_collision(x).any(axis=-1)


@pytest.mark.parametrize("measurement", ["shared", "independent"])
def test_estimate_contains_the_true_state_inside_and_outside_x(measurement):
    """Over random and runaway episodes (agent 0 accelerating until it leaves X, where the env
    clips its measurement), the box always contains the true state and stays bounded; inside X
    it is never wider than the measurement's noise box (under independent noise it meets every
    agent's measurement)."""
    env = rebar_env.parallel_env("circle-swap", n_agents=3, max_steps=40, measurement=measurement)
    system = env.unwrapped.system
    box = StateBox(system)
    rng = np.random.default_rng(0)
    outside = 0
    for episode in range(6):
        env.reset(seed=episode)
        base = env.unwrapped
        box.reset(base.measurement)
        while env.agents:
            u = rng.uniform(-1.0, 1.0, (3, 2))
            if episode % 2:
                u[0] = (1.0, 1.0)  # runs away: leaves X within a few steps
            env.step({a: u[k] for k, a in enumerate(env.possible_agents)})
            assert box.update(system.clip_control(u), base.measurement)
            x = base.true_state
            assert np.all(box.lo <= x) and np.all(x <= box.hi)
            assert np.isfinite(box.lo).all() and np.isfinite(box.hi).all()
            inside = system.in_domain(x).all()
            outside += not inside
            if inside:
                assert np.all(box.hi - box.lo <= 2 * system.eps + 1e-6)
    assert outside > 20  # the runaway episodes did leave X
    assert box.resets == 0


def _crowded(rng, n_agents):
    y = np.zeros((n_agents, 4))
    y[:, POSITION] = rng.uniform(-1.5, 1.5, (n_agents, 2))
    y[:, 2:] = rng.uniform(-1.0, 1.0, (n_agents, 2))
    return y


def test_a_plan_the_check_calls_safe_is_safe_for_every_sampled_true_state():
    """Plans from the MILP and braking plans with a positive margin: 2,000 true states sampled in
    the box each, stepped through the plan and 30 zero-control steps by the system's dynamics:
    no pair collides, and the agents are at rest at the end."""
    system = rebar_env.make_scenario("circle-swap", n_agents=3).system
    planner = StoppingPlanner(system, horizon=4)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(40):
        y = _crowded(rng, 3)
        if _collides(system, y):
            continue
        lo, hi = y - system.eps, y + system.eps
        target = rng.uniform(-1.0, 1.0, (3, 2))
        for plan in (planner.solve(lo, hi, target), planner.braking(lo, hi, target)[0]):
            if plan is None or not planner.margin(lo, hi, plan) > 0:
                continue
            checked += 1
            x = _true_states(rng, lo, hi, 2000)
            for k in range(len(plan) + 30):
                x = system.step(x, plan[k] if k < len(plan) else np.zeros((3, 2)))
                assert not _collides(system, x).any()
            rest = system.step(x, np.zeros((3, 2)))
            assert np.abs(rest[..., POSITION] - x[..., POSITION]).max() < 1e-6
    assert checked >= 15


def test_the_milp_finds_a_plan_where_braking_collides():
    """Two double integrators head-on 1.5 apart at full speed: braking stops them 0.5 apart, in
    collision; swerving sideways is safe, and the MILP finds it, close to the target."""
    system = rebar_env.make_scenario("circle-swap", n_agents=2).system  # |u| <= 1, dt 0.5
    planner = StoppingPlanner(system, horizon=4)
    y = np.array([[0.0, 0.0, 1.0, 0.0], [1.5, 0.0, -1.0, 0.0]])
    lo, hi = y - system.eps, y + system.eps
    ahead = np.array([[1.0, 0.0], [-1.0, 0.0]])  # the learner: full speed ahead
    assert planner.braking(lo, hi, ahead)[1] < 0
    assert planner.braking(lo, hi, -ahead)[1] < 0  # braking hard too
    plan = planner.solve(lo, hi, ahead)
    assert plan is not None
    assert planner.margin(lo, hi, plan) > PLAN_MARGIN
    assert np.abs(plan[0, :, 1]).max() > 0.1  # it swerves


def test_a_plan_carries_over_to_the_next_estimate():
    """From a plan's first step (a true state in the box, a new noisy measurement), the rest of
    the plan is safe from the next estimate with at least the plan's margin (the shield never
    loses a plan it had)."""
    system = rebar_env.make_scenario("circle-swap", n_agents=3).system
    planner = StoppingPlanner(system, horizon=4)
    rng = np.random.default_rng(2)
    carried = 0
    for _ in range(40):
        y = _crowded(rng, 3)
        box = planner.box
        box.lo, box.hi = y - system.eps, y + system.eps
        plan = planner.solve(box.lo, box.hi, rng.uniform(-1.0, 1.0, (3, 2)))
        if plan is None:
            continue
        before = planner.margin(box.lo, box.hi, plan)
        if not before > PLAN_MARGIN:
            continue
        x = _true_states(rng, box.lo, box.hi, 1)[0]
        for _ in range(3):  # follow the plan for three steps
            x = system.step(x, plan[0])
            meas = system.measure(x, rng)
            assert box.update(plan[0], meas[None])
            plan = planner.shift(plan)
            after = planner.margin(box.lo, box.hi, plan)
            assert after >= before - 1e-7
            before = after
        carried += 1
    assert carried >= 15


def reference_margin(planner: StoppingPlanner, lo, hi, plan, brake_from: int = -1):
    """The plan check in plain numpy, step by step (the compiled kernel must agree): the margin
    and the actions applied (braking by least squares from ``brake_from`` on)."""
    sys_ = planner.system
    centre = 0.5 * (lo + hi)
    radius = np.maximum(hi - centre, centre - lo)
    radius = np.where(radius > 0, radius + planner.box.pad, 0.0)
    worst, rest, applied = np.inf, None, []
    for k in range(planner.horizon + REST_STEPS):
        if k >= planner.horizon:
            u = np.zeros((planner.n_agents, 2))
        elif 0 <= brake_from <= k:
            drift = np.einsum("nij,nj->ni", sys_.A[:, 2:4], centre) + sys_.c[:, 2:4]
            u = np.stack([np.linalg.lstsq(sys_.B[a, 2:4], -drift[a], rcond=None)[0]
                          for a in range(planner.n_agents)])  # fmt: skip
            u = sys_.clip_control(u)
        else:
            u = plan[k]
        if k < planner.horizon:
            applied.append(u)
        centre = sys_.step(centre, u, clipped=True)
        radius = np.einsum("nij,nj->ni", np.abs(sys_.A), radius) + planner.box.pad
        rel = centre[planner.pj, POSITION] - centre[planner.pi, POSITION]
        rad = radius[planner.pi, POSITION] + radius[planner.pj, POSITION]
        g = planner.normals
        m = np.max(rel @ g.T - planner.support - rad @ np.abs(g).T, axis=1)
        worst = min(worst, float(m.min()))
        if k >= planner.horizon - 1:
            pos = centre[:, POSITION]
            if rest is not None and np.any(np.abs(pos - rest) > STOP_TOL):
                return -np.inf, np.stack(applied)
            rest = pos
    return worst, np.stack(applied)


@pytest.mark.parametrize("name", ["circle-swap", "rvo-pair-si"])
def test_the_compiled_check_is_the_numpy_check(name):
    """The kernel's margins and braking actions equal a step-by-step numpy version (1e-12)."""
    system = rebar_env.make_scenario(name).system
    planner = StoppingPlanner(system, horizon=4)
    rng = np.random.default_rng(4)
    n = system.n_agents
    for _ in range(30):
        y = _crowded(rng, n) + (5.0 if name == "rvo-pair-si" else 0.0) * np.array([1, 1, 0, 0])
        lo, hi = y - system.eps, y + system.eps
        plan = rng.uniform(system.u_low, system.u_high, (4, n, 2))
        plan[-1] = 0.0
        want, _ = reference_margin(planner, lo, hi, plan)
        got = planner.margin(lo, hi, plan)
        assert got == pytest.approx(want, abs=1e-12) or want == got == -np.inf
        braked, braked_margin = planner.braking(lo, hi, plan[0])
        want_m, want_plan = reference_margin(planner, lo, hi, braked, brake_from=1)
        np.testing.assert_allclose(braked, want_plan, atol=1e-12)
        assert braked_margin == pytest.approx(want_m, abs=1e-12)
        assert planner.margin(lo, hi, braked) == pytest.approx(want_m, abs=1e-12)


def test_available_only_where_rest_is_certain():
    """A double integrator with velocity noise cannot be known to be at rest: no plan."""
    for name in ("rvo-pair-si", "rvo-pair-di", "circle-swap"):
        assert StoppingPlanner(rebar_env.make_scenario(name).system).available, name
    system = rebar_env.make_scenario("rvo-pair-di").system
    noisy = dataclasses.replace(system, eps=np.full((2, 4), 0.1))
    assert not StoppingPlanner(noisy).available
    y = np.array([[1.0, 1.0, 0.0, 0.0], [8.0, 8.0, 0.0, 0.0]])
    assert StoppingPlanner(noisy).solve(y - 0.1, y + 0.1, np.zeros((2, 2))) is None


@pytest.mark.parametrize("n_agents", [4])
def test_the_shield_with_plans_stops_a_greedy_learner_colliding(tmp_path, n_agents):
    """``circle-swap`` with four greedy agents driving through the centre: alone they collide;
    shielded with stopping plans (over a certificate of braking backups that is not verified
    safe), no episode collides and every step has a plan."""
    scenario = rebar_env.make_scenario("circle-swap", n_agents=n_agents)
    greedy = GreedyPolicy(scenario)
    alone = run_episodes(scenario, greedy, 8, 3, progress=False)
    assert alone["collision_rate"] > 0.5
    cert = box_certificate(tmp_path, n_agents, radius=1.2)
    env = ShieldWrapper(rebar_env.parallel_env(scenario), cert, mode="shield",
                        stopping_plan=True)  # fmt: skip
    collided, planless = 0, 0
    for seed in episode_seeds(3, 8):
        obs, _ = env.reset(seed=int(seed))
        hit = False
        while env.agents:
            u = greedy(np.stack([obs[a] for a in env.possible_agents])[None])[0]
            obs, _, _, _, infos = env.step(dict(zip(env.possible_agents, u, strict=True)))
            hit |= bool(env.unwrapped.pair_collisions.any())
            planless += env._plan is None
        collided += hit
    assert collided == 0
    assert planless == 0


def test_a_proposal_with_a_safe_stopping_plan_is_never_overridden(tmp_path):
    """With stopping plans, the shield overrides a proposal only when applying it and then braking
    is not a safe stopping plan from the estimate or it would take an agent out of X (checked at
    every step of random learners), and no step collides."""
    cert = box_certificate(tmp_path, 3, radius=1.2)
    env = ShieldWrapper(rebar_env.parallel_env("circle-swap", n_agents=3, max_steps=40), cert,
                        mode="shield", stopping_plan=True)  # fmt: skip
    planner = env._planner
    rng = np.random.default_rng(6)
    overridden = 0
    for episode in range(6):
        env.reset(seed=episode)
        while env.agents:
            u = rng.uniform(-1.0, 1.0, (3, 2))
            lo, hi = planner.box.lo.copy(), planner.box.hi.copy()
            _, own = planner.braking(lo, hi, u)
            in_x = planner.stays_in_domain(lo, hi, u)
            _, _, _, _, infos = env.step(dict(zip(env.possible_agents, u, strict=True)))
            intervened = any(infos[a]["shield"]["shield_intervened"] for a in env.possible_agents)
            overridden += intervened
            if own > PLAN_MARGIN and in_x:
                assert not intervened
            assert not env.unwrapped.pair_collisions.any()
    assert overridden > 10  # the test saw overrides


def test_a_proposal_that_leaves_x_is_still_refused(tmp_path):
    """An agent at the wall of X driving out of it, far from the others: its braking plan is
    safe, but the shield with stopping plans still keeps it in X (as the certificate's decision
    does), and the agent does not leave."""
    cert = box_certificate(tmp_path, 3, radius=1.2)
    env = ShieldWrapper(rebar_env.parallel_env("circle-swap", n_agents=3), cert, mode="shield",
                        stopping_plan=True)  # fmt: skip
    system = env.unwrapped.system
    x0 = np.array([[system.x_high[0, 0] - 0.6, 0.0, 0.9, 0.0],
                   [-3.0, 3.0, 0.0, 0.0], [-3.0, -3.0, 0.0, 0.0]])  # fmt: skip
    env.reset(seed=0, options={"initial_state": x0})
    lo, hi = env._planner.box.lo.copy(), env._planner.box.hi.copy()
    out = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert env._planner.braking(lo, hi, out)[1] > PLAN_MARGIN  # safe, but leaves X
    assert not env._planner.stays_in_domain(lo, hi, out)
    _, _, _, _, infos = env.step(dict(zip(env.possible_agents, out, strict=True)))
    assert infos["agent_0"]["shield"]["shield_intervened"]
    assert system.in_domain(env.unwrapped.true_state).all()


def test_a_control_at_the_bound_of_u_stays_in_x():
    """A single integrator's next velocity is its control, given exactly: a control at the bound
    of U (and so a velocity at the bound of X) stays in X; one past a wall does not."""
    system = rebar_env.make_scenario("rvo-pair-si").system
    planner = StoppingPlanner(system)
    y = np.array([[5.0, 5.0, 0.0, 0.0], [2.0, 2.0, 0.0, 0.0]])
    planner.box.reset(y[None])
    lo, hi = planner.box.lo, planner.box.hi
    full = np.array([[1.0, 0.0], [0.0, -1.0]])
    assert planner.stays_in_domain(lo, hi, full)
    y[0, 0] = system.x_high[0, 0] - 1.2  # the box's edge ends 0.3 past the wall
    planner.box.reset(y[None])
    assert not planner.stays_in_domain(planner.box.lo, planner.box.hi, full)
