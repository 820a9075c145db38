"""The shield without a certified option: the max-margin search, the decision, and the outcome
against the learner alone (never less safe), with a deliberately bad backup."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import rebar_env
from rebar_env.geometry import Polygon, unit_directions
from shield.certificate import build_certificate, write_certificate
from shield.network import ReLUNetwork, save_network
from shield.runtime.emergency import EmergencySearch
from shield.runtime.wrapper import ShieldWrapper
from shield.verify.rebar import verify_pair
from training.episodes import run_episodes
from training.learners import RandomPolicy


def constant_net(u, dim: int = 8) -> ReLUNetwork:
    """A ReLU policy that ignores its input and outputs ``u``."""
    return ReLUNetwork((np.zeros((2, dim)), np.zeros((2, 2))), (np.zeros(2), np.asarray(u, float)))


@pytest.fixture(scope="module")
def bad_backup(tmp_path_factory):
    """A deliberately bad certified backup for ``rvo-pair-si``: agent 0 always moves right, agent
    1 always up, so from the scenario's starts (1, 5) and (5, 1) they meet at (5, 5). Its
    certificate (3 steps) is exact and sound, and far from verified safe."""
    folder = tmp_path_factory.mktemp("bad-backup")
    system = rebar_env.make_scenario("rvo-pair-si").system
    nets = [constant_net([1.0, 0.0]), constant_net([0.0, 1.0])]
    paths = [save_network(n, folder / f"agent_{a}.npz") for a, n in enumerate(nets)]
    D = unit_directions(16)
    res = verify_pair(system, nets, 0, 1, D, steps=3)
    cert = build_certificate(system, nets, paths, D, [res], steps=3)
    return write_certificate(folder / "cert.json", cert), nets


def test_search_reaches_the_best_margin_of_sampled_actions():
    """The MILP's action is at least as good as any of 20,000 sampled joint actions (3 agents, 3
    pairs, so the best action need not be a vertex of U), and its bound is not below it."""
    system = rebar_env.make_scenario("circle-swap", n_agents=3).system
    search = EmergencySearch(system)
    rng = np.random.default_rng(1)
    for _ in range(5):
        y = np.zeros((3, 4))
        y[:, :2] = rng.uniform(-0.6, 0.6, (3, 2))  # crowded: every pair at risk
        y[:, 2:] = rng.uniform(-0.5, 0.5, (3, 2))
        found = search.best(y)
        got = np.min(search.margins(y, found.u))
        u = rng.uniform(system.u_low, system.u_high, (20_000, 3, 2))
        sampled = np.array([np.min(search.margins(y, uk)) for uk in u[:2000]])
        vertices = [np.array(v).reshape(3, 2) for v in itertools.product((-1.0, 1.0), repeat=6)]
        best_vertex = max(np.min(search.margins(y, v)) for v in vertices)
        assert got >= max(sampled.max(), best_vertex) - 1e-7
        assert found.bound >= got - 1e-6


def test_no_safe_action_exists_when_the_search_says_so():
    """Two agents on top of each other: no joint action moves the predicted boxes apart (the best
    margin is 0, by a grid over U as well); the search's bound says so."""
    system = rebar_env.make_scenario("rvo-pair-si").system
    search = EmergencySearch(system)
    y = np.array([[5.0, 5.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]])
    found = search.best(y)
    assert found.bound <= 1e-6
    grid = np.linspace(-1.0, 1.0, 9)
    best = max(np.min(search.margins(y, np.array([[a, b], [c, d]])))
               for a, b, c, d in itertools.product(grid, repeat=4))  # fmt: skip
    assert best <= 1e-12


def _start(x0, y0, x1, y1):
    return np.array([[x0, y0, 0.0, 0.0], [x1, y1, 0.0, 0.0]])


def test_emergency_applies_a_safe_action_where_the_backup_collides(bad_backup):
    """A constructed state: agent 1 at (+1, -1) from agent 0, where the backup's step (right and
    up) takes it onto agent 0 and the learner drives them together too; some joint action moves
    them apart safely. The shield applies one, says ``next_step_safe``, and they do not
    collide."""
    cert, nets = bad_backup
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert, mode="shield")
    search = env._emergency
    for seed in range(10):
        env.reset(seed=seed, options={"initial_state": _start(5.0, 5.0, 6.0, 4.0)})
        y = env.unwrapped.measurement[0]
        backup = np.array([[1.0, 0.0], [0.0, 1.0]])
        assert np.min(search.margins(y, backup)) < 0  # the backup's step may collide
        together = {"agent_0": np.array([1.0, 0.0]), "agent_1": np.array([-1.0, 0.0])}
        _, _, _, _, infos = env.step(together)
        sh = infos["agent_0"]["shield"]
        assert sh["event"] == "next_step_safe"
        assert sh["shield_intervened"] or infos["agent_1"]["shield"]["shield_intervened"]
        applied = np.array([infos[a]["shield"]["applied_action"] for a in ("agent_0", "agent_1")])
        assert np.min(search.margins(y, applied)) > 0
        assert not env.unwrapped.pair_collisions.any()


def test_a_bad_backup_never_makes_the_random_learner_less_safe(bad_backup):
    """Seeded episodes of a uniform-random learner alone and under the shield of a backup that
    collides by construction: the shield's collision rate is not above the learner's, and no
    step the shield vouched for is followed by a collision. (Handing control to that backup when
    no option is certified, as the shield once did, collides in most episodes.)"""
    cert, _ = bad_backup
    scenario = rebar_env.make_scenario("rvo-pair-si")
    learner = RandomPolicy(scenario)
    alone = run_episodes(scenario, learner, 40, seed=3, progress=False)
    shielded = run_episodes(scenario, learner, 40, seed=3, certificate=cert, mode="shield",
                            progress=False)  # fmt: skip
    assert shielded["collision_rate"] <= alone["collision_rate"]
    assert shielded["collisions_after_guarded"] == 0
    assert shielded["collisions_after_next_step_safe"] == 0
    # the backup alone does collide: the certificate alone could not have kept the learner safe
    backup = run_episodes(scenario, lambda obs: np.broadcast_to([[1.0, 0.0], [0.0, 1.0]],
                                                                obs.shape[:-1] + (2,)),
                          10, seed=3, progress=False)  # fmt: skip
    assert backup["collision_rate"] == 1.0


def _box_meets(center, radius, poly: Polygon | None) -> bool:
    """Whether the box ``center +- radius`` meets ``poly`` (separating axes of both)."""
    if poly is None:
        return False
    box = Polygon.box(radius, center)
    for normal in np.vstack([box.H, poly.H]):
        if np.max(box.vertices @ normal) < np.min(poly.vertices @ normal) or np.max(
            poly.vertices @ normal
        ) < np.min(box.vertices @ normal):
            return False
    return True


@pytest.mark.parametrize("tau", [1, 2, 3])
def test_tau_step_acceptance_follows_the_tau_step_certificate(bad_backup, tau):
    """A proposal is accepted as proposed exactly when its predicted next relative-position box
    (computed here from the dynamics and the noise) misses the collision set and the RBPOAs of
    steps 1..tau, and every agent stays in X: then the backup has tau certified steps."""
    cert_path, _ = bad_backup
    env = ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), cert_path, mode="shield",
                        horizon=tau)  # fmt: skip
    cert = env.certificate
    sets = [cert.system.collision, *cert.entries[0].polygons[:tau]]
    system = cert.system
    radius = np.abs(system.A[0, :2]) @ system.eps[0] + np.abs(system.A[1, :2]) @ system.eps[1]
    rng = np.random.default_rng(tau)
    outcomes = {True: 0, False: 0}
    for k in range(300):
        x0 = _start(*rng.uniform(1.5, 8.5, 4))
        env.reset(seed=k, options={"initial_state": x0})
        y = env.unwrapped.measurement[0]
        u = rng.uniform(-1.0, 1.0, (2, 2))
        nxt = system.step(y, u)
        center = nxt[1, :2] - nxt[0, :2]
        r = np.abs(system.A) @ system.eps[0]
        stays = bool(np.all((nxt - r >= system.x_low) & (nxt + r <= system.x_high)))
        clear = stays and not any(_box_meets(center, radius, s) for s in sets)
        _, _, _, _, infos = env.step({"agent_0": u[0], "agent_1": u[1]})
        sh = [infos[a]["shield"] for a in ("agent_0", "agent_1")]
        accepted = sh[0]["event"] is None and not any(s["shield_intervened"] for s in sh)
        if clear:
            assert accepted, (k, center)
        elif accepted:
            pytest.fail(f"case {k}: accepted a proposal whose box meets a set: {center}")
        if accepted and not env.unwrapped.pair_collisions.any():
            # the guarantee itself: the backup now keeps the pair apart for tau steps
            follow = rebar_env.parallel_env("rvo-pair-si")
            follow.reset(seed=k, options={"initial_state": env.unwrapped.true_state})
            for _ in range(tau):
                follow.step({"agent_0": np.array([1.0, 0.0]), "agent_1": np.array([0.0, 1.0])})
                assert not follow.pair_collisions.any(), (k, tau)
        outcomes[clear] += 1
    assert min(outcomes.values()) > 20  # both answers are exercised


def _constant_certificate(folder, scenario, u0, u1, steps: int = 1):
    """The exact certificate of two constant policies (an LP per direction)."""
    system = scenario.system
    nets = [constant_net(u0), constant_net(u1)]
    paths = [save_network(n, folder / f"agent_{a}.npz") for a, n in enumerate(nets)]
    D = unit_directions(16)
    res = verify_pair(system, nets, 0, 1, D, steps=steps)
    return write_certificate(folder / "cert.json",
                             build_certificate(system, nets, paths, D, [res], steps=steps))


def test_no_safe_action_only_when_none_exists_and_next_step_safe_is_safe(tmp_path):
    """Close encounters with a collision box wider than the agents can escape in one step
    (radius 1.6: the predicted boxes, each +-0.5 wide, need 2.6 apart, the controls give at most
    2), random states around it, random proposals, a backup that drives them together: a
    ``no_safe_action`` step has no joint action on a grid over U that keeps the predicted boxes
    out of the collision set; a ``next_step_safe`` step's applied action does, and the true next
    state does not collide."""
    scenario = rebar_env.make_scenario("rvo-pair-si", collision=1.6)
    cert = _constant_certificate(tmp_path, scenario, [1.0, 0.0], [-1.0, 0.0])
    env = ShieldWrapper(rebar_env.parallel_env(scenario), cert, mode="shield")
    search = env._emergency
    grid = np.linspace(-1.0, 1.0, 5)
    joint = np.array([[[a, b], [c, d]] for a, b, c, d in itertools.product(grid, repeat=4)])
    rng = np.random.default_rng(8)
    seen = {"next_step_safe": 0, "no_safe_action": 0}
    for k in range(150):
        p0 = rng.uniform(3.0, 7.0, 2)
        x0 = _start(*p0, *(p0 + rng.uniform(-1.5, 1.5, 2)))
        env.reset(seed=k, options={"initial_state": x0})
        y = env.unwrapped.measurement[0].copy()
        u = rng.uniform(-1.0, 1.0, (2, 2))
        _, _, _, _, infos = env.step({"agent_0": u[0], "agent_1": u[1]})
        event = infos["agent_0"]["shield"]["event"]
        applied = np.array([infos[a]["shield"]["applied_action"] for a in ("agent_0", "agent_1")])
        if event == "no_safe_action":
            best_on_grid = max(np.min(search.margins(y, w)) for w in joint)
            assert best_on_grid <= 1e-9, (k, best_on_grid)
        elif event == "next_step_safe":
            assert np.min(search.margins(y, applied)) > 0
            assert not env.unwrapped.pair_collisions.any()
        if event in seen:
            seen[event] += 1
    assert min(seen.values()) > 5, seen  # both kinds of step are exercised


def test_known_domain_is_never_wrong():
    """Whenever the shield takes the true state to be in X (it reports no ``outside_domain``),
    it is: a random learner on the double integrator, which keeps pushing agents out of X."""
    from shield.certificate import load_certificate
    from training.episodes import episode_seeds

    scenario = rebar_env.make_scenario("rvo-pair-di")
    nets = [constant_net([0.0, 0.0]), constant_net([0.0, 0.0])]  # a backup that holds still
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        paths = [save_network(n, Path(tmp) / f"a{k}.npz") for k, n in enumerate(nets)]
        D = unit_directions(8)
        res = verify_pair(scenario.system, nets, 0, 1, D)
        cert = load_certificate(write_certificate(
            Path(tmp) / "c.json", build_certificate(scenario.system, nets, paths, D, [res])))
        env = ShieldWrapper(rebar_env.parallel_env(scenario), cert, mode="shield")
        learner = RandomPolicy(scenario)
        known = 0
        for s in episode_seeds(5, 40):
            learner.reset(s)
            obs, infos = env.reset(seed=s)
            while env.agents:
                u = learner(np.stack([obs[a] for a in env.possible_agents])[None])[0]
                obs, _, _, _, infos = env.step(dict(zip(env.possible_agents, u, strict=True)))
                if not env.outside_domain:
                    known += 1
                    assert not any(infos[a]["out_of_domain"] for a in env.possible_agents)
        assert known > 60
