"""CLI smoke tests through ``training.cli.main`` with tiny budgets, and bad inputs (exit 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.cli import main


def test_help_of_every_command(capsys):
    for cmd in ("collect", "train-bc", "train-rl", "rollout"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0
        assert "--seed" in capsys.readouterr().out


def test_collect_train_rollout(tmp_path, capsys):
    data = tmp_path / "d.npz"
    assert (
        main(
            [
                "collect",
                "--samples",
                "3000",
                "--rollout-episodes",
                "4",
                "--out",
                str(data),
                "--no-progress",
            ]
        )
        == 0
    )
    summary = json.loads(data.with_suffix(".json").read_text())
    assert summary["n_samples"] > 3000 and summary["expert"] == "rvo"
    with np.load(data) as f:
        assert f["obs"].shape[1:] == (1, 8)
    out = tmp_path / "bc"
    assert (
        main(["train-bc", "--data", str(data), "--epochs", "2", "--out", str(out), "--no-progress"])
        == 0
    )
    assert "val loss" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["val_loss"] > 0 and s["data_size"] == summary["n_samples"]
    assert {p.name for p in out.iterdir()} >= {"agent_0.npz", "agent_1.npz", "agent_0.json"}
    res = tmp_path / "r.json"
    gif = tmp_path / "r.gif"
    assert (
        main(
            [
                "rollout",
                "--policies",
                str(out),
                "--episodes",
                "5",
                "--out",
                str(res),
                "--gif",
                str(gif),
                "--no-progress",
            ]
        )
        == 0
    )
    m = json.loads(res.read_text())
    assert m["episodes"] == 5 and 0.0 <= m["collision_rate"] <= 1.0 and gif.is_file()
    assert m["imitation_mse"] is not None and "goal_reach_rate" in capsys.readouterr().out


def test_train_bc_collects_itself(tmp_path):
    out = tmp_path / "bc"
    assert (
        main(
            [
                "train-bc",
                "--scenario",
                "rvo-pair-si",
                "--expert",
                "rvo",
                "--samples",
                "2000",
                "--epochs",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["data_size"] == 2000 and s["expert"] == "rvo"
    assert (out / "agent_0.npz").is_file() and (out / "agent_1.npz").is_file()


def test_train_rl_tiny(tmp_path):
    out = tmp_path / "ppo"
    assert (
        main(
            [
                "train-rl",
                "--scenario",
                "crossing",
                "--timesteps",
                "512",
                "--n-envs",
                "2",
                "--n-steps",
                "64",
                "--batch-size",
                "64",
                "--eval-episodes",
                "3",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["evaluation"]["episodes"] == 3 and len(s["sha256"]) == 4


@pytest.mark.parametrize(
    "argv, message",
    [
        (["rollout", "--scenario", "nope"], "unknown name 'nope'"),
        (["rollout", "--policies", "expert:nope"], "unknown name 'nope'"),
        (["rollout", "--policies", "{tmp}/missing"], "policy directory not found"),
        (["train-bc", "--expert", "nope", "--samples", "10"], "unknown name 'nope'"),
        (["train-bc", "--data", "{tmp}/none.npz"], "dataset file not found"),
        (["collect", "--samples", "10", "--out", "{tmp}/d.txt"], "must end in .npz"),
        (["rollout", "--policies", "{tmp}/wide"], "takes 12 inputs"),
    ],
)
def test_bad_inputs_exit_2(argv, message, tmp_path, capsys):
    import torch

    from training.policies import make_mlp, save_policy

    for i in range(2):
        save_policy(make_mlp(12, [3], 2, dtype=torch.float64), tmp_path / "wide" / f"agent_{i}.npz")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"rebar {argv[0]}: error:") and message in err
