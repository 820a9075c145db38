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
    printed = capsys.readouterr().out
    assert "val loss" in printed and "own episodes (100): collisions" in printed
    # two epochs on 3,000 samples: a pair that does not reach its goals, and the warning says so
    assert "a poor backup for the runtime shield" in printed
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


# -- an instant CLI: torch and SB3 load only in the commands that need them ------------------------

HEAVY = ("torch", "stable_baselines3")


def _loaded_after(code: str) -> list[str]:
    """The heavy modules in ``sys.modules`` after running ``code`` in a fresh interpreter."""
    import subprocess
    import sys

    probe = f"{code}\nimport json, sys\nprint(json.dumps([m for m in {HEAVY} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_and_parser_do_not_load_torch():
    code = "import training.cli\ntraining.cli.build_parser()"
    assert _loaded_after(code) == []


def test_help_of_every_command_does_not_load_torch():
    code = (
        "import contextlib, io\nfrom training.cli import COMMANDS, main\n"
        "for name in [None, *(c.replace('_', '-') for c in COMMANDS)]:\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        main(['--help'] if name is None else [name, '--help'])"
    )
    assert _loaded_after(code) == []


def test_config_defaults_are_the_algorithms_configs():
    """The CLI reads its defaults from the torch-free configs; the algorithms use the same
    classes (re-exported), so the defaults cannot drift apart."""
    from training import bc, configs, rl
    from training.cli import build_parser

    assert bc.BCConfig is configs.BCConfig and rl.RLConfig is configs.RLConfig
    args = build_parser().parse_args(["train-rl"])
    d = configs.RLConfig()
    assert (args.timesteps, args.n_envs, args.lr, args.pi) == (
        d.total_timesteps, d.n_envs, d.learning_rate, d.pi)  # fmt: skip
    args = build_parser().parse_args(["train-bc"])
    b = configs.BCConfig()
    assert (args.epochs, args.batch_size, args.lr, args.patience) == (
        b.epochs, b.batch_size, b.lr, b.patience)  # fmt: skip


def test_commands_without_torch_run_without_it(tmp_path):
    """``rebar rollout`` of a policy directory and ``rebar export`` never import torch."""
    import importlib.util

    from shield.network import ReLUNetwork
    from training.policies import save_policy

    r = np.random.default_rng(0)
    pols, out = str(tmp_path / "p"), str(tmp_path / "o")
    for i in range(2):
        w = (r.normal(size=(4, 8)), r.normal(size=(2, 4)))
        net = ReLUNetwork(w, (np.zeros(4), np.zeros(2)))
        save_policy(net, tmp_path / "p" / f"agent_{i}.npz")
    code = (
        "from training.cli import main\n"
        f"assert main(['rollout', '--policies', {pols!r}, '--episodes', '1', '--no-progress']) == 0"
    )
    if importlib.util.find_spec("onnx") is not None:
        code += f"\nassert main(['export', {pols!r}, '--onnx', {out!r}]) == 0"
    assert _loaded_after(code) == []
