"""The one episode runner: metrics on cases with known answers, one seeding scheme, GIFs."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from rebar_env.experts import make_expert
from rebar_env.scenarios import make_scenario
from training.episodes import episode_seeds, record_gif, run_episodes
from training.learners import resolve_policy


@pytest.fixture(scope="module")
def pair():
    return make_scenario("rvo-pair-si")


def test_expert_reaches_both_goals(pair):
    expert, desc = resolve_policy("expert", pair)
    m = run_episodes(pair, expert, 40, seed=0, expert=expert, progress=False)
    assert desc == "expert:rvo"
    assert m["goal_reach_rate"] >= 0.95 and m["all_at_goal_rate"] >= 0.95
    assert m["imitation_mse"] == 0.0  # the expert imitates itself exactly
    assert m["mean_episode_length"] < pair.max_steps
    assert m["episodes"] == 40 and 0.0 <= m["collision_rate"] <= 0.1


def test_standing_still_never_reaches_and_runs_full_length(pair):
    expert = make_expert("rvo", pair)

    def still(obs):
        return np.zeros((*np.shape(obs)[:-1], 2))

    m = run_episodes(pair, still, 10, seed=0, expert=expert, progress=False)
    assert m["goal_reach_rate"] == 0.0 and m["all_at_goal_rate"] == 0.0
    assert m["collision_rate"] == 0.0  # starts are 4 apart, collision box radius 1
    assert m["mean_episode_length"] == pair.max_steps
    assert m["mean_return"] == pytest.approx(0.0)  # no progress, no control cost
    assert m["imitation_mse"] > 0.1


def test_head_on_collision_is_counted():
    s = make_scenario("rvo-pair-si", start_jitter=0.0)

    def to_middle(obs):
        x = np.asarray(obs)[..., 0, :].reshape(-1, 2, 4)
        u = np.clip(np.array([5.0, 5.0]) - x[:, :, :2], -1, 1)
        return np.broadcast_to(u, (x.shape[0], 2, 2))

    m = run_episodes(s, to_middle, 5, seed=0, progress=False)
    assert m["collision_rate"] == 1.0 and m["success_rate"] == 0.0


def test_same_seed_same_episodes(pair):
    expert = make_expert("rvo", pair)
    a = run_episodes(pair, expert, 20, seed=3, progress=False)
    b = run_episodes(pair, expert, 20, seed=3, progress=False)
    assert a == b
    c = run_episodes(pair, expert, 20, seed=4, progress=False)
    assert c["mean_return"] != a["mean_return"]


def test_episode_k_is_the_env_reset_with_its_seed(pair):
    """The one seeding scheme: episode k of seed s is ``reset(seed=episode_seeds(s, n)[k])``."""
    import rebar_env

    expert = make_expert("rvo", pair)
    seeds = episode_seeds(7, 5)
    assert seeds == [int(v) for v in np.random.SeedSequence(7).generate_state(5)]
    env = rebar_env.parallel_env(pair)
    returns = []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        ret = 0.0
        while env.agents:
            u = expert(np.stack([obs[a] for a in env.possible_agents])[None])[0]
            obs, rew, *_ = env.step(dict(zip(env.possible_agents, u, strict=True)))
            ret += sum(rew.values()) / 2
        returns.append(ret)
    m = run_episodes(pair, expert, 5, seed=7, progress=False)
    assert m["mean_return"] == pytest.approx(np.mean(returns), rel=1e-12)


def test_gif(pair, tmp_path):
    expert = make_expert("rvo", pair)
    path = record_gif(pair, expert, tmp_path / "ep.gif", seed=0)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames >= 3


def test_unknown_specs(pair, tmp_path):
    with pytest.raises(ValueError, match="unknown name 'nope'"):
        resolve_policy("expert:nope", pair)
    with pytest.raises(FileNotFoundError, match="not found"):
        resolve_policy(tmp_path / "none", pair)
