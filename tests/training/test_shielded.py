"""Shielded rollouts, `rebar evaluate`, `rebar rollout --shield`, PPO with the shield in the loop.

The certificate is computed here by the real verifier (HiGHS) for the paper's released
single-integrator pair, with few directions and a short time limit per MILP: looser than the
exact RBPOA, but sound, which is all these tests rely on.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import rebar_env
from training.callbacks import ShieldStatsCallback
from training.cli import main
from training.compare import compare_shielded
from training.episodes import EVENTS, run_episodes
from training.learners import RandomPolicy, resolve_policy
from training.policies import load_policy_set
from training.rl import train_rl_shielded
from training.vec_env import ShieldedVecEnv


def shielded_rollouts(scenario, policy, cert, mode, n, seed=0, **kw):
    """The runner through the shield (the tests' shorthand)."""
    return run_episodes(scenario, policy, n, seed, certificate=cert, mode=mode, **kw)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
POLICIES = SHARED / "reference" / "rebar-policies" / "single_integrator"
SCENARIO = "rvo-pair-si"


@pytest.fixture(scope="module")
def cert_path(si_certificate) -> Path:
    """The session's certificate of the paper's single-integrator pair (tests/conftest.py)."""
    return si_certificate


@pytest.fixture(scope="module")
def backup_dir(cert_path) -> Path:
    """A policy directory holding the certified pair (epoch 19)."""
    return POLICIES


def _check_rates(m: dict) -> None:
    for k in (
        "collision_rate",
        "goal_reach_rate",
        "success_rate",
        "certified_fraction",
        "intervention_rate",
        "agent_intervention_rate",
        "out_of_domain_rate",
    ):
        assert 0.0 <= m[k] <= 1.0, k


def test_random_policy_is_uniform_in_u_and_reseedable():
    scenario = rebar_env.make_scenario("rvo-pair-di")
    policy, name = resolve_policy("random", scenario, seed=3)
    assert name == "random" and isinstance(policy, RandomPolicy)
    u = policy(np.zeros((500, 2, 8)))
    assert u.shape == (500, 2, 2)
    assert np.all(u >= scenario.system.u_low) and np.all(u <= scenario.system.u_high)
    assert u.min() < 0.8 * scenario.system.u_low.min()  # spread over the box, not a point
    policy.reset(7)
    a = policy(np.zeros((1, 2, 8)))
    policy.reset(7)
    np.testing.assert_array_equal(a, policy(np.zeros((1, 2, 8))))
    with pytest.raises(ValueError, match="obs"):
        policy(np.zeros((1, 3, 8)))


def test_flag_mode_is_the_unshielded_env_and_certified_steps_are_safe(cert_path, backup_dir):
    """Flag mode applies the proposed actions: same episodes as the plain env, hand-rolled."""
    scenario = rebar_env.make_scenario(SCENARIO)
    policy = load_policy_set(backup_dir, scenario.system)
    m = shielded_rollouts(scenario, policy, cert_path, "flag", 8, seed=5, progress=False)
    _check_rates(m)
    assert m["intervention_rate"] == 0 and m["agent_interventions"] == 0
    assert m["collisions_after_certified"] == 0  # the certified policies themselves run
    assert m["certified_fraction"] > 0
    assert m["guarded_steps"] is None and m["collisions_after_guarded"] is None
    # the same seeded episodes on the plain env
    seeds = np.random.SeedSequence(5).generate_state(8)
    env = rebar_env.parallel_env(SCENARIO)
    returns, collided, steps = [], [], 0
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        ret, col = 0.0, False
        while env.agents:
            u = policy(np.stack([obs[a] for a in env.possible_agents])[None])[0]
            obs, rew, _, _, info = env.step({a: u[k] for k, a in enumerate(env.possible_agents)})
            ret += sum(rew.values()) / 2
            col |= info["agent_0"]["collided"]
            steps += 1
        returns.append(ret)
        collided.append(col)
    assert m["steps"] == steps
    assert m["mean_return"] == pytest.approx(np.mean(returns))
    assert m["collision_rate"] == pytest.approx(np.mean(collided))
    # and the runner without the shield sees exactly these episodes
    plain = run_episodes(scenario, policy, 8, seed=5, progress=False)
    for key in ("steps", "mean_return", "collision_rate", "goal_reach_rate", "mean_episode_length"):
        assert plain[key] == m[key], key


def test_rollout_and_evaluate_see_the_same_episodes(cert_path, tmp_path, capsys):
    """The same seed: ``rebar rollout`` and the unshielded run of ``rebar evaluate`` agree on
    every episode metric (one runner, one seeding scheme), for a random learner too."""
    roll, ev = tmp_path / "roll.json", tmp_path / "ev.json"
    common = ["--scenario", SCENARIO, "--episodes", "6", "--seed", "4", "--no-progress"]
    assert main(["rollout", *common, "--policies", "random", "--out", str(roll)]) == 0
    assert main(["evaluate", *common, "--policy", "random", "--shield", str(cert_path),
                 "--out", str(ev)]) == 0  # fmt: skip
    capsys.readouterr()
    a, b = json.loads(roll.read_text()), json.loads(ev.read_text())["unshielded"]
    for key in ("steps", "mean_return", "collision_rate", "goal_reach_rate",
                "mean_episode_length", "mean_return_per_agent", "collision_steps"):  # fmt: skip
        assert a[key] == b[key], key


def test_shield_mode_random_learner_guarded_steps_never_collide(cert_path):
    scenario = rebar_env.make_scenario(SCENARIO)
    m = shielded_rollouts(
        scenario, RandomPolicy(scenario), cert_path, "shield", 20, seed=1, progress=False
    )
    _check_rates(m)
    assert m["collisions_after_guarded"] == 0
    assert m["guarded_steps"] + sum(m["events"].values()) == m["steps"]
    assert m["guarded_steps"] > 0 and m["intervention_rate"] > 0.05
    assert m["agent_interventions"] >= m["intervention_rate"] * m["steps"] - 1e-9
    assert m["mean_correction_norm"] > 0
    again = shielded_rollouts(
        scenario, RandomPolicy(scenario), cert_path, "shield", 20, seed=1, progress=False
    )
    assert again["mean_return"] == m["mean_return"] and again["events"] == m["events"]


def test_evaluate_command_end_to_end(cert_path, tmp_path, capsys):
    out, png = tmp_path / "ev.json", tmp_path / "ev.png"
    args = ["evaluate", "--scenario", SCENARIO, "--policy", "random", "--shield", str(cert_path)]
    args += ["--episodes", "12", "--seed", "2", "--out", str(out), "--plot", str(png)]
    assert main([*args, "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "without shield" in text and "intervention rate" in text and "backup alone" in text
    res = json.loads(out.read_text())
    assert res["backup"]["mode"] == "flag" and res["backup"]["episodes"] == 12
    assert res["scenario"] == SCENARIO and res["episodes"] == 12 and res["policy"] == "random"
    free, guarded = res["unshielded"], res["shielded"]
    assert free["mode"] == "flag" and guarded["mode"] == "shield"
    for m in (free, guarded):
        _check_rates(m)
        assert m["episodes"] == 12 and m["seed"] == 2
        assert set(m["events"]) == set(EVENTS)
    assert free["intervention_rate"] == 0 and free["agent_interventions"] == 0
    assert sum(free["events"].values()) == 0
    assert guarded["collisions_after_guarded"] == 0
    assert guarded["intervention_rate"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_evaluate_with_stopping_plans(cert_path, tmp_path, capsys):
    """``rebar evaluate --stopping-plan``: the random learner collides alone in some of these
    episodes; shielded with stopping plans in none, and the plans decide some of its steps."""
    out = tmp_path / "ev.json"
    args = ["evaluate", "--scenario", SCENARIO, "--policy", "random", "--shield", str(cert_path),
            "--episodes", "20", "--seed", "1", "--out", str(out), "--stopping-plan"]  # fmt: skip
    assert main([*args, "--no-progress"]) == 0
    res = json.loads(out.read_text())
    free, guarded = res["unshielded"], res["shielded"]
    assert free["collision_rate"] > 0
    assert guarded["collision_rate"] == 0
    assert guarded["events"]["stopping_plan"] > 0
    assert free["events"]["stopping_plan"] == 0  # flag mode decides nothing


def test_the_backup_as_learner_is_only_overridden_when_it_would_collide(cert_path, backup_dir):
    """The certified pair proposing its own actions: a pair that offends is switched to the
    backup, i.e. to the same actions, so the shield changes an action only when no certified
    option is left and the backup's own action is predicted to collide; then the shield is never
    less safe than the backup alone, on the same episodes."""
    scenario = rebar_env.make_scenario(SCENARIO)
    policy = load_policy_set(backup_dir, scenario.system)
    res = compare_shielded(scenario, policy, cert_path, 12, seed=0, progress=False)
    free, guarded = res["unshielded"], res["shielded"]
    assert guarded["collisions_after_guarded"] == 0
    assert guarded["collisions_after_next_step_safe"] == 0
    assert guarded["collision_rate"] <= free["collision_rate"]
    # overrides only at steps without a certified option whose proposal was not predicted safe
    emergencies = guarded["events"]["next_step_safe"] + guarded["events"]["no_safe_action"]
    emergencies += guarded["events"]["outside_domain"]
    assert guarded["agent_interventions"] <= 2 * emergencies
    if guarded["agent_interventions"] == 0:
        assert guarded["mean_return"] == pytest.approx(free["mean_return"])


def test_rollout_command_with_shield(cert_path, backup_dir, tmp_path, capsys):
    out = tmp_path / "flag.json"
    base = ["rollout", "--scenario", SCENARIO, "--episodes", "4", "--no-progress"]
    assert main([*base, "--policies", str(backup_dir), "--shield", str(cert_path)] + [
        "--mode", "flag", "--out", str(out)
    ]) == 0  # fmt: skip
    flag = json.loads(out.read_text())
    assert flag["mode"] == "flag" and flag["collisions_after_certified"] == 0
    assert flag["intervention_rate"] == 0 and flag["imitation_mse"] is not None
    gif = tmp_path / "s.gif"
    assert main([*base, "--policies", "random", "--shield", str(cert_path)] + [
        "--mode", "shield", "--out", str(out), "--gif", str(gif)
    ]) == 0  # fmt: skip
    sh = json.loads(out.read_text())
    assert sh["mode"] == "shield" and sh["collisions_after_guarded"] == 0
    assert sh["intervention_rate"] > 0 and gif.stat().st_size > 1000
    assert "certified_fraction" in capsys.readouterr().out


def test_bad_inputs_give_clear_errors(cert_path, tmp_path, capsys):
    missing = tmp_path / "nope.json"
    common = ["--policy", "random", "--episodes", "2", "--out", str(tmp_path / "o.json")]
    assert main(["evaluate", "--scenario", SCENARIO, "--shield", str(missing), *common]) == 2
    assert "certificate file not found" in capsys.readouterr().err
    assert main(["evaluate", "--scenario", "rvo-pair-di", "--shield", str(cert_path), *common]) == 2
    err = capsys.readouterr().err
    assert "rvo-pair-di" in err and "different" in err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["rollout", "--shield", str(bad), "--episodes", "1", "--no-progress"]) == 2
    assert "not a JSON certificate" in capsys.readouterr().err
    assert main(["train-rl", "--scenario", SCENARIO, "--shield", str(missing)]) == 2
    assert "certificate file not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate", "--scenario", SCENARIO, "--policy", "random", "--out", "x.json"])
    scenario = rebar_env.make_scenario(SCENARIO)
    with pytest.raises(ValueError, match="mode"):
        shielded_rollouts(scenario, RandomPolicy(scenario), cert_path, "nope", 1)


def test_vec_env_slots_truncation_and_proposed_actions(cert_path):
    scenario = rebar_env.make_scenario(SCENARIO)
    from training.vec_env import RebarVecEnv

    venv = ShieldedVecEnv(scenario, cert_path, n_envs=2, seed=0, max_steps=5)
    ref = RebarVecEnv(scenario, 2)
    assert venv.num_envs == 4
    assert venv.observation_space == ref.observation_space
    assert venv.action_space == ref.action_space
    obs = venv.reset()
    assert obs.shape == (4, 8) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    for t in range(5):
        actions = rng.uniform(-1.5, 1.5, size=(4, 2))
        venv.step_async(actions)
        obs, rew, dones, infos = venv.step_wait()
        assert rew.shape == (4,)
        for s, info in enumerate(infos):
            # the wrapper saw the action SB3 passed (clipped to U), whatever it applied
            np.testing.assert_allclose(info["shield"]["proposed_action"], actions[s])
        assert "shield_env" in infos[0] and "shield_env" in infos[2]
        assert "shield_env" not in infos[1]
        assert dones.all() == (t == 4)
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (8,)
        assert info["shield_episode"]["steps"] == 5
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])  # obs is after reset


def test_train_rl_with_shield_refuses_log_files_without_a_folder(cert_path):
    scenario = rebar_env.make_scenario(SCENARIO)
    with pytest.raises(ValueError, match="log_formats.*out_dir"):
        train_rl_shielded(scenario, cert_path, None, None, log_formats=["csv"])


def test_train_rl_with_shield_logs_shield_keys(cert_path, tmp_path):
    from training.rl import RLConfig

    class Spy(ShieldStatsCallback):
        """Also checks that the env received what PPO sampled (clipped), slot by slot."""

        matched = 0

        def _on_step(self) -> bool:
            clipped = self.locals["clipped_actions"]
            for s, info in enumerate(self.locals["infos"]):
                np.testing.assert_allclose(info["shield"]["proposed_action"], clipped[s], atol=1e-6)
                Spy.matched += 1
            return super()._on_step()

    scenario = rebar_env.make_scenario(SCENARIO)
    config = RLConfig(
        total_timesteps=512, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, progress=False
    )
    model, policies, summary = train_rl_shielded(
        scenario, cert_path, config, tmp_path / "ppo", intervention_penalty=0.1, callback=Spy()
    )
    assert Spy.matched == 512
    rows = list(csv.DictReader((tmp_path / "ppo" / "progress.csv").open()))
    assert len(rows) >= 2
    for key in (
        "shield/intervention_rate",
        "shield/certified_fraction",
        "shield/event_next_step_safe",
        "shield/event_no_safe_action",
        "shield/event_outside_domain",
        "shield/collisions_after_guarded",
    ):
        assert key in rows[0], key
    for row in rows:
        if row["shield/intervention_rate"]:
            assert 0.0 <= float(row["shield/intervention_rate"]) <= 1.0
            assert 0.0 <= float(row["shield/certified_fraction"]) <= 1.0
            assert float(row["shield/collisions_after_guarded"]) == 0
    sh = summary["shield"]
    assert sh["env_steps"] == 512 // 2 and sh["buffer_action"] == "proposed"
    assert sh["intervention_rate"] > 0  # an untrained PPO gets overridden
    assert (tmp_path / "ppo" / "agent_0.npz").is_file() and policies.n_agents == 2


def test_train_rl_with_stopping_plans(cert_path, tmp_path):
    """PPO with the shield's stopping plans in the loop: the plans decide steps, nothing
    collides during training, and ``rebar train-rl --stopping-plan`` reaches the wrapper."""
    from training.rl import RLConfig

    scenario = rebar_env.make_scenario(SCENARIO)
    config = RLConfig(
        total_timesteps=256, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, progress=False
    )
    _, _, summary = train_rl_shielded(scenario, cert_path, config, tmp_path / "ppo",
                                      stopping_plan=True)  # fmt: skip
    sh = summary["shield"]
    assert sh["events"]["stopping_plan"] > 0
    assert sh["collision_rate"] == 0
    out = tmp_path / "cli"
    assert main(["train-rl", "--scenario", SCENARIO, "--shield", str(cert_path),
                 "--stopping-plan", "--timesteps", "128", "--n-envs", "2", "--n-steps", "64",
                 "--batch-size", "64", "--eval-episodes", "3", "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    done = json.loads((out / "summary.json").read_text())
    assert done["shield"]["events"]["stopping_plan"] > 0
    assert done["evaluation_shielded"]["collision_rate"] == 0
