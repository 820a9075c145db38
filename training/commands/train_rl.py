"""``rebar train-rl``: PPO (SB3) with a ReLU actor, exported in the verifier's format.

With ``--shield cert.json`` PPO trains with the runtime shield in the loop
(:func:`training.rl.train_rl_shielded`): the shield statistics go to the SB3 log under
``shield/...`` (``<out>/progress.csv``) and to ``summary.json``. PPO's buffer holds the action
the policy *proposed* (sampled), not the one the shield applied: the likelihood ratio of PPO is
only valid for actions drawn from the policy; the override is part of the environment.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from training.commands._util import add_common, int_list, scenario_of, table, write_summary
from training.configs import RLConfig

NAME = "train-rl"
HELP = "train a parameter-shared PPO policy with a verifiable ReLU actor"
FLAGS = {"certificate": "--shield", "policies": "--shield"}
"""Library fields -> this command's flags (error messages)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar train-rl``."""
    add_common(parser, default_scenario="crossing")
    d = RLConfig()
    parser.add_argument(
        "--out", default=None, help="output directory (default: runs/ppo-<scenario>)"
    )
    parser.add_argument("--timesteps", type=int, default=d.total_timesteps, help="total steps")
    parser.add_argument("--n-envs", type=int, default=d.n_envs, help="batched environments")
    parser.add_argument("--n-steps", type=int, default=d.n_steps, help="rollout length per slot")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="PPO minibatch")
    parser.add_argument("--lr", type=float, default=d.learning_rate, help="learning rate")
    parser.add_argument("--pi", type=int_list, default=d.pi, help="actor hidden sizes (20,20)")
    parser.add_argument("--vf", type=int_list, default=d.vf, help="critic hidden sizes (64,64)")
    parser.add_argument("--init", default=None, help="warm-start the actor from a BC directory")
    parser.add_argument(
        "--eval-episodes", type=int, default=100, help="evaluation episodes after training"
    )
    parser.add_argument(
        "--shield",
        default=None,
        metavar="CERT",
        help="train with the runtime shield in the loop (certificate of the backup policies). "
        "PPO's buffer keeps the PROPOSED (sampled) action, not the applied one: PPO's "
        "likelihood ratio is only valid for the action the policy sampled; the override is "
        "the environment's business (it shows in the next state and the reward)",
    )
    parser.add_argument(
        "--shield-mode",
        choices=("shield", "flag"),
        default="shield",
        help="with --shield: 'shield' overrides unsafe actions (default), 'flag' only reports",
    )
    parser.add_argument(
        "--intervention-penalty",
        type=float,
        default=0.0,
        help="with --shield: subtracted from an agent's reward on steps it was overridden",
    )
    parser.add_argument(
        "--stopping-plan",
        action="store_true",
        help="with --shield: the shield's stopping plans too (no collision once a step has a "
        "plan; ShieldWrapper(stopping_plan=True)), in training and in the shielded evaluation",
    )


def run(args: argparse.Namespace) -> int:
    """Train, export, evaluate, print a table and write ``summary.json``."""
    from training.episodes import run_episodes
    from training.policies import load_policy_set
    from training.rl import train_rl, train_rl_shielded  # torch and SB3: here, not for --help

    scenario = scenario_of(args)
    out = Path(args.out or f"runs/ppo-{scenario.name}")
    init = load_policy_set(args.init, scenario.system) if args.init else None
    config = RLConfig(
        total_timesteps=args.timesteps,
        n_envs=args.n_envs,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        pi=args.pi,
        vf=args.vf,
        seed=args.seed,
        progress=args.progress,
    )
    if args.shield:
        from shield.certificate import open_certificate

        cert = open_certificate(args.shield, scenario.system, f"scenario {scenario.name!r}")
        _, policies, summary = train_rl_shielded(
            scenario,
            args.shield,
            config,
            out,
            init=init,
            mode=args.shield_mode,
            intervention_penalty=args.intervention_penalty,
            stopping_plan=args.stopping_plan,
        )
    else:
        _, policies, summary = train_rl(scenario, config, out, init=init)
    if args.eval_episodes > 0 and args.shield:
        summary["evaluation_shielded"] = run_episodes(
            scenario,
            policies,
            args.eval_episodes,
            seed=args.seed + 1,
            certificate=cert,
            mode="shield",
            stopping_plan=args.stopping_plan,
            progress=args.progress,
        )
    if args.eval_episodes > 0:
        summary["evaluation"] = run_episodes(
            scenario,
            load_policy_set(out, scenario.system),
            args.eval_episodes,
            seed=args.seed + 1,
            progress=args.progress,
        )
    write_summary(str(out / "summary.json"), summary)
    rows = [
        ("scenario", scenario.name),
        ("timesteps", summary["total_timesteps"]),
        ("recent episode return", summary["recent_episode_return"]),
        ("wall time (s)", summary["wall_time_s"]),
        ("policies", str(out)),
    ]
    ev = summary.get("evaluation")
    if ev:
        rows += [(k, ev[k]) for k in ("goal_reach_rate", "collision_rate", "mean_return")]
    sh = summary.get("shield")
    if sh:
        rows += [
            ("shield (training) intervention rate", sh["intervention_rate"]),
            ("shield (training) certified fraction", sh["certified_fraction"]),
        ]
    ev = summary.get("evaluation_shielded")
    if ev:
        rows += [
            (f"shielded {k}", ev[k])
            for k in ("goal_reach_rate", "collision_rate", "intervention_rate")
        ]
    print(table(rows, "rebar train-rl"))
    return 0
