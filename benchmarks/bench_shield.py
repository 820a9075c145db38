"""The runtime shield judged by outcomes: learners with and without it, on the same seeded episodes.

For every scenario (``rvo-pair-si``, ``rvo-pair-di``, ``circle-swap`` with 4 agents), backup
(``good``: behavior cloning with the sizes docs/shielded-rl.md gives, plus DAgger rounds on
``circle-swap``; ``poor``: the small sizes the docs used to give) and learner (``random``,
``greedy``, a short ``ppo`` run, the ``expert``), this runs the learner alone and under the
shield (``shield`` mode) on the same seeded episodes
(:func:`training.episodes.run_episodes`) and prints: collision rate alone and shielded,
collisions after a guarded step (must be 0), after a ``next_step_safe`` step (must be 0), the
intervention rate, the certified fraction of steps, the goal rate and the return. The backup's
own figures (the certified pair run alone) come first. ``--horizons`` repeats the shielded runs
with the shield certifying ``tau`` steps ahead (a ``--steps``-step certificate);
``--stopping-plan`` repeats them with the shield's stopping plans (rows ``learner@tau+plan``).

Everything it trains and verifies is kept in ``--work`` (default ``runs/bench-shield``): a second
run reuses the policies and certificates (delete a folder to retrain it). The first run takes
tens of minutes on a 2-core machine (BC data, verification, PPO); later ones a few minutes.

    python benchmarks/bench_shield.py [--scenarios rvo-pair-si,rvo-pair-di,circle-swap]
        [--episodes 100] [--seed 7] [--horizons 1,2,3] [--json F] [--plot F] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rebar_env.geometry import unit_directions  # noqa: E402
from rebar_env.scenarios import make_scenario  # noqa: E402
from shield.certificate import load_certificate  # noqa: E402
from shield.verify import VerifyOptions, run_verification  # noqa: E402

SCENARIOS = {
    "rvo-pair-si": {},
    "rvo-pair-di": {},
    "circle-swap": {"n_agents": 4},
}
"""Scenario name -> overrides."""
STEPS = {"circle-swap": 1}
"""Certificate steps where they differ from ``--steps`` (six pairs: one step keeps the first run
of the benchmark within tens of minutes)."""

BACKUPS = {
    # the sizes of docs/shielded-rl.md (a good backup in a few minutes on 2 cores)
    "good": {"samples": 500_000, "rollout_episodes": 2000, "hidden": [8, 8], "epochs": 40,
             "batch_size": 2048},
    # the sizes the docs used to give: a backup that collides in most of its own episodes
    "poor": {"samples": 40_000, "rollout_episodes": 0, "hidden": None, "epochs": 6,
             "batch_size": 256},
}  # fmt: skip
DAGGER = {"circle-swap": {"iterations": 4, "episodes": 500}}
"""DAgger rounds of the ``good`` backup where plain cloning is not enough (``circle-swap``: the
plain pair collides in 13% of its own episodes, with 4 rounds of 500 episodes in 0%)."""
LEARNERS = ("random", "greedy", "ppo", "expert")


def _scenario(name: str):
    return make_scenario(name, **SCENARIOS[name])


def train_backup(scenario, kind: str, folder: Path, seed: int) -> Path:
    """Behavior-clone the scenario's expert with the ``kind`` sizes into ``folder`` (cached)."""
    if (folder / "summary.json").is_file():
        return folder
    from training.bc import BCConfig, dagger, train_bc
    from training.datasets import collect_rollouts, collect_uniform, get_expert

    size = BACKUPS[kind]
    expert = get_expert("default", scenario)
    data = collect_uniform(scenario, expert, size["samples"], seed, progress=False)
    if size["rollout_episodes"]:
        data = data.concat(collect_rollouts(scenario, expert, size["rollout_episodes"], seed + 1,
                                            progress=False))  # fmt: skip
    data.meta["expert"] = scenario.expert
    config = BCConfig(hidden_sizes=size["hidden"], epochs=size["epochs"],
                      batch_size=size["batch_size"], patience=max(3, size["epochs"] // 4),
                      seed=seed, progress=False)  # fmt: skip
    rounds = DAGGER.get(scenario.name) if kind == "good" else None
    if rounds:  # the learner's own states, relabelled by the expert (seeds as rebar train-bc's)
        dagger(scenario, expert, data, config, seed=seed + 100, out_dir=folder, **rounds)
    else:
        train_bc(scenario, data, config, folder)
    return folder


def verify_backup(scenario, policies: Path, out: Path, steps: int, time_limit: float) -> Path:
    """The backup's certificate: 40 directions, ``steps`` steps, every pair (cached)."""
    if out.is_file() and load_certificate(out).complete:
        return out
    from shield.network import load_network

    paths = [policies / f"agent_{a}.npz" for a in range(scenario.n_agents)]
    nets = [load_network(p, input_dim=scenario.system.joint_state_dim) for p in paths]
    run_verification(scenario.system, nets, paths, unit_directions(40), out,
                     options=VerifyOptions(steps=steps, time_limit=time_limit),
                     backend="process", cache=None)  # fmt: skip
    return out


def train_ppo(scenario, folder: Path, seed: int, timesteps: int) -> Path:
    """A short PPO run (the learner of job 3; cached)."""
    if (folder / "summary.json").is_file():
        return folder
    from training.rl import RLConfig, train_rl

    train_rl(scenario, RLConfig(total_timesteps=timesteps, n_envs=8, seed=seed, progress=False),
             folder)  # fmt: skip
    return folder


def _learner(name: str, scenario, work: Path, seed: int, ppo_steps: int):
    from training.learners import resolve_policy

    if name == "ppo":
        return resolve_policy(train_ppo(scenario, work / "ppo", seed, ppo_steps), scenario)[0]
    return resolve_policy(name, scenario, seed=seed)[0]


KEYS = ("collision_rate", "collisions_after_guarded", "collisions_after_next_step_safe",
        "intervention_rate", "certified_fraction", "goal_reach_rate", "mean_return")  # fmt: skip


def _row(m: dict[str, Any]) -> dict[str, Any]:
    return {k: m.get(k) for k in KEYS} | {"events": m.get("events")}


def run(args) -> dict[str, Any]:
    from shield.certificate import load_policies
    from training.episodes import run_episodes
    from training.policies import load_policy_set

    work = Path(args.work)
    results: dict[str, Any] = {"episodes": args.episodes, "seed": args.seed, "scenarios": {}}
    for name in args.scenarios:
        scenario = _scenario(name)
        sdir = work / name
        out: dict[str, Any] = {"backups": {}, "learners": {}}
        kw = dict(progress=False)
        learners = {ln: _learner(ln, scenario, sdir, args.seed, args.ppo_steps)
                    for ln in args.learners}  # fmt: skip
        for ln, policy in learners.items():
            alone = run_episodes(scenario, policy, args.episodes, args.seed, **kw)
            out["learners"][ln] = _row(alone)
        for kind in args.backups:
            t0 = time.perf_counter()
            pol = train_backup(scenario, kind, sdir / f"bc-{kind}", args.seed)
            cert_path = verify_backup(scenario, pol, sdir / f"cert-{kind}.json",
                                      STEPS.get(name, args.steps), args.time_limit)  # fmt: skip
            cert = load_certificate(cert_path)
            backup = load_policies(cert)
            own = run_episodes(scenario, load_policy_set(pol, scenario.system), args.episodes,
                               args.seed, **kw)  # fmt: skip
            entry: dict[str, Any] = {
                "backup_alone": _row(own),
                "certificate": {"verified_safe": cert.verified_safe, "steps": cert.n_steps,
                                "prepared_s": round(time.perf_counter() - t0, 1)},
                "shielded": {},
            }  # fmt: skip
            for ln, policy in learners.items():
                for tau in args.horizons:
                    if tau > cert.n_steps:
                        continue
                    for plan in (False, True) if args.stopping_plan else (False,):
                        m = run_episodes(scenario, policy, args.episodes, args.seed,
                                         certificate=cert, mode="shield", backup=backup,
                                         horizon=tau, exact_reach=args.exact_reach,
                                         stopping_plan=plan, **kw)  # fmt: skip
                        entry["shielded"][f"{ln}@{tau}{'+plan' if plan else ''}"] = _row(m)
            out["backups"][kind] = entry
        results["scenarios"][name] = out
    return results


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:5.1f}%"


def print_table(results: dict[str, Any]) -> list[str]:
    """The grid as text lines (also returned)."""
    lines = [f"{results['episodes']} episodes per run, seed {results['seed']}; collisions: "
             "share of episodes; after guarded / next_step_safe: counts (must be 0)"]  # fmt: skip
    head = (f"{'scenario':<12} {'backup':<5} {'learner@tau':<14} {'alone':>7} {'shielded':>8} "
            f"{'guarded':>7} {'1-step':>6} {'interv.':>7} {'certif.':>7} {'goal':>7} "
            f"{'return':>7}")  # fmt: skip
    lines.append(head)
    for name, s in results["scenarios"].items():
        for kind, b in s["backups"].items():
            own = b["backup_alone"]
            lines.append(
                f"{name:<12} {kind:<5} {'(backup)':<14} {_pct(own['collision_rate']):>7} "
                f"{'':>8} {'':>7} {'':>6} {'':>7} {'':>7} {_pct(own['goal_reach_rate']):>7} "
                f"{own['mean_return']:7.2f}"
            )
            for key, m in b["shielded"].items():
                alone = s["learners"][key.split("@")[0]]
                lines.append(
                    f"{name:<12} {kind:<5} {key:<14} {_pct(alone['collision_rate']):>7} "
                    f"{_pct(m['collision_rate']):>8} {m['collisions_after_guarded']!s:>7} "
                    f"{m.get('collisions_after_next_step_safe')!s:>6} "
                    f"{_pct(m['intervention_rate']):>7} {_pct(m['certified_fraction']):>7} "
                    f"{_pct(m['goal_reach_rate']):>7} {m['mean_return']:7.2f}"
                )  # fmt: skip
    for line in lines:
        print(line)
    return lines


def plot(results: dict[str, Any], path: str) -> None:
    """Collision rate alone vs shielded, one bar pair per (scenario, backup, learner) at tau 1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from shield.plot import save_figure

    labels, alone, shielded, interv = [], [], [], []
    for name, s in results["scenarios"].items():
        for kind, b in s["backups"].items():
            for key, m in b["shielded"].items():
                ln, tau = key.split("@")
                if tau not in ("1", "1+plan"):
                    continue
                labels.append(f"{name}\n{kind} / {ln}{' +plan' if 'plan' in tau else ''}")
                alone.append(s["learners"][ln]["collision_rate"])
                shielded.append(m["collision_rate"])
                interv.append(m["intervention_rate"])
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(8, 0.6 * len(labels)), 4.2))
    ax.bar(x - 0.3, alone, 0.3, label="collisions, learner alone", color="#9aa5b1")
    ax.bar(x, shielded, 0.3, label="collisions, with the shield", color="#2b7bba")
    ax.bar(x + 0.3, interv, 0.3, label="intervention rate (steps)", color="#f0a030")
    ax.set_xticks(x, labels, rotation=90, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"the shield by outcomes, {results['episodes']} seeded episodes per bar")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--backups", default=",".join(BACKUPS))
    p.add_argument("--learners", default=",".join(LEARNERS))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--horizons", default="1", help="comma list of tau (shield horizon)")
    p.add_argument("--exact-reach", action="store_true",
                   help="the shield's exact reach test too (ShieldWrapper(exact_reach=True))")
    p.add_argument("--stopping-plan", action="store_true",
                   help="also every shielded run with the shield's stopping plans "
                        "(ShieldWrapper(stopping_plan=True)), rows 'learner@tau+plan'")
    p.add_argument("--steps", type=int, default=3, help="steps of the backups' certificates")
    p.add_argument("--time-limit", type=float, default=10.0, help="seconds per MILP")
    p.add_argument("--ppo-steps", type=int, default=20_000)
    p.add_argument("--work", default=str(ROOT / "runs" / "bench-shield"))
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None)
    args = p.parse_args(argv)
    args.scenarios = [s for s in args.scenarios.split(",") if s]
    args.backups = [s for s in args.backups.split(",") if s]
    args.learners = [s for s in args.learners.split(",") if s]
    args.horizons = [int(t) for t in args.horizons.split(",") if t]
    os.makedirs(args.work, exist_ok=True)
    t0 = time.perf_counter()
    results = run(args)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    results["lines"] = print_table(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        plot(results, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
