"""Online check speed: microseconds per pair and per env step, both backends, N = 2, 10, 50;
and the shielded env's steps/s beside the plain env's for N = 10 (flag and shield modes).

The RBPOAs are synthetic (an L-inf box of radius 2.5 in 40 directions for every pair; the
backup policies random [20, 20] ReLU nets), which costs the check and the shield exactly what a
real certificate of that size costs; no verification is run. Run:
``python benchmarks/bench_online.py [--json PATH]``. Figures are medians of repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

import numpy as np

import rebar_env
from rebar_env import Polygon, make_scenario, unit_directions
from shield.certificate import (
    PairEntry,
    PairSets,
    StepEntry,
    build_certificate,
    step_verified_safe,
    write_certificate,
)
from shield.network import ReLUNetwork, save_network
from shield.runtime.online import OnlineChecker
from shield.runtime.wrapper import ShieldWrapper


def _checker(n_agents: int, directions: int = 40) -> tuple[OnlineChecker, object]:
    scenario = (
        make_scenario("circle-swap", n_agents=n_agents)
        if n_agents > 2
        else make_scenario("rvo-pair-si")
    )
    system = scenario.system
    dirs = unit_directions(directions)
    offs = Polygon.box(2.5).support(dirs)
    sets = [PairSets(p, (dirs,), (offs,), (False,)) for p in system.pairs]
    return OnlineChecker(system, sets), scenario


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run(batch: int = 1000, repeats: int = 7) -> list[dict]:
    """Measure every configuration; returns one row per N."""
    rows = []
    rng = np.random.default_rng(0)
    for n in (2, 10, 50):
        chk, scenario = _checker(n)
        system = scenario.system
        n_pairs = len(system.pairs)
        y = rng.uniform(system.x_low, system.x_high, size=(batch, n, 4))
        batched = _median_seconds(lambda chk=chk, y=y: chk.check(y), repeats)
        single = _median_seconds(lambda chk=chk, y=y: chk.check(y[0]), repeats * 5)
        mid = 0.5 * (system.x_low + system.x_high)
        y_in = np.ascontiguousarray(mid + 0.1 * (y[0] - mid))  # inside X: every pair is tested
        assert not chk.check_one(y_in)[1]
        hot = _median_seconds(
            lambda chk=chk, y=y_in: [chk.check_one(y) for _ in range(100)], repeats
        )
        n_lp = max(1, 400 // n_pairs)
        highs = _median_seconds(
            lambda chk=chk, y=y, n_lp=n_lp: chk.check(y[:n_lp], backend="highs"), 3
        )
        rows.append(
            {
                "n_agents": n,
                "pairs": n_pairs,
                "exact_batched_us_per_pair": 1e6 * batched / (batch * n_pairs),
                "exact_us_per_step": 1e6 * single,
                "exact_us_per_pair_single_step": 1e6 * single / n_pairs,
                "check_one_us_per_step": 1e6 * hot / 100,
                "highs_us_per_pair": 1e6 * highs / (n_lp * n_pairs),
                "batch": batch,
            }
        )
    return rows


def synthetic_certificate(n_agents: int, folder: str, directions: int = 40) -> str:
    """A certificate file with box RBPOAs for every pair of ``circle-swap`` (timing only)."""
    system = make_scenario("circle-swap", n_agents=n_agents).system
    rng = np.random.default_rng(0)
    d_in = system.joint_state_dim
    nets, paths = [], []
    for a in range(n_agents):
        net = ReLUNetwork(
            (rng.normal(size=(20, d_in)) * 0.1, rng.normal(size=(20, 20)) * 0.1,
             np.zeros((2, 20))),  # the backup holds its velocity (u = 0)
            (np.zeros(20), np.zeros(20), np.zeros(2)),
        )  # fmt: skip
        paths.append(str(save_network(net, os.path.join(folder, f"agent_{a}.npz"))))
        nets.append(net)
    dirs = unit_directions(directions)
    offs = Polygon.box(2.5).support(dirs).tolist()
    safe = step_verified_safe(system.collision, dirs, offs, False)
    step = StepEntry(dirs, tuple(offs), False, ("optimal",) * directions, safe)
    pairs = [PairEntry((i, j), (step,), 0.0, safe) for i, j in system.pairs]
    out = os.path.join(folder, "certificate.json")
    write_certificate(out, build_certificate(system, nets, paths, dirs, pairs))
    return out


class _Runner:
    """One env and its learner's proposals, stepped in blocks (resetting when an episode ends)."""

    def __init__(self, env, learner: str, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        scale = 1.0 if learner == "random" else 0.0  # "hold": u = 0, the shield's accept path
        self.env = env
        self.actions = [
            {a: scale * rng.uniform(-1, 1, 2) for a in env.possible_agents} for _ in range(64)
        ]
        self.k = 0
        self.seconds = 0.0
        env.reset(seed=seed)

    def run(self, n_steps: int) -> float:
        env, actions, first = self.env, self.actions, self.k
        start = time.perf_counter()
        for k in range(first, first + n_steps):
            if not env.agents:
                env.reset()
            env.step(actions[k % 64])
        seconds = time.perf_counter() - start
        self.k = first + n_steps
        self.seconds += seconds
        return seconds


def run_shielded(
    n_agents: int = 10, n_steps: int = 3000, repeats: int = 5, block: int = 100
) -> dict:
    """Steps/s of the plain env and of the ShieldWrapper (flag, shield), side by side.

    Two learners: ``hold`` (zero controls: the shield accepts every proposal after one
    prediction) and ``random`` (uniform controls: most proposals are refused and replaced); the
    ``plan-`` runs are the shield with stopping plans.
    The four envs take turns in blocks of ``block`` steps (the order rotating), so that all of
    them see the same machine: on a noisy machine the plain env alone varies by 2x from one
    second to the next. Each repeat runs ``n_steps`` steps of every env and gives one ratio per
    mode (its seconds over the plain env's); the figures are medians over the repeats.
    """
    runs = ("plain", "flag", "shield-hold", "shield-random", "plan-hold", "plan-random")
    rates: dict[str, list[float]] = {k: [] for k in runs}
    ratios: dict[str, list[float]] = {k: [] for k in runs}
    with tempfile.TemporaryDirectory() as folder:
        cert = synthetic_certificate(n_agents, folder)

        def make():
            return rebar_env.parallel_env("circle-swap", n_agents=n_agents)

        runners = {
            "plain": _Runner(make(), "random"),
            "flag": _Runner(ShieldWrapper(make(), cert), "random"),
            "shield-hold": _Runner(ShieldWrapper(make(), cert, mode="shield"), "hold"),
            "shield-random": _Runner(ShieldWrapper(make(), cert, mode="shield"), "random"),
            # with stopping plans (ShieldWrapper(stopping_plan=True))
            "plan-hold": _Runner(ShieldWrapper(make(), cert, mode="shield", stopping_plan=True),
                                 "hold"),
            "plan-random": _Runner(ShieldWrapper(make(), cert, mode="shield", stopping_plan=True),
                                   "random"),
        }  # fmt: skip
        for runner in runners.values():
            runner.run(block)  # warm up (compiled kernels, caches)
        order = list(runs)
        for _ in range(repeats):
            seconds = dict.fromkeys(runs, 0.0)
            blocks = max(1, n_steps // block)
            for b in range(blocks):
                turn = b % len(order)
                for k in order[turn:] + order[:turn]:
                    seconds[k] += runners[k].run(block)
            for k in runs:
                rates[k].append(blocks * block / seconds[k])
                ratios[k].append(seconds["plain"] / seconds[k])
    out: dict = {"n_agents": n_agents, "block": block, "repeats": repeats}
    for k in runs:
        out[f"{k}_steps_per_s"] = statistics.median(rates[k])
        out[f"{k}_ratio"] = statistics.median(ratios[k])
        out[f"{k}_ratio_range"] = [min(ratios[k]), max(ratios[k])]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--batch", type=int, default=1000)
    args = parser.parse_args()
    rows = run(batch=args.batch)
    print(
        f"{'N':>4} {'pairs':>6} {'exact batched':>15} {'exact/step':>12} {'check_one':>11} "
        f"{'HiGHS/pair':>12}"
    )
    for r in rows:
        print(
            f"{r['n_agents']:>4} {r['pairs']:>6} {r['exact_batched_us_per_pair']:>12.3f} us "
            f"{r['exact_us_per_step']:>9.1f} us {r['check_one_us_per_step']:>8.1f} us "
            f"{r['highs_us_per_pair']:>9.1f} us"
        )
    print("(exact/step: check() of one state; check_one: the shield's compiled per-step check)")
    print("paper (Gurobi LP): 1400 us per pair")
    shielded = run_shielded()
    print(f"N={shielded['n_agents']} env steps/s (ratio to the plain env):")
    for k in ("plain", "flag", "shield-hold", "shield-random", "plan-hold", "plan-random"):
        lo, hi = shielded[f"{k}_ratio_range"]
        print(
            f"  {k:14s} {shielded[f'{k}_steps_per_s']:8.0f}  {shielded[f'{k}_ratio']:.2f}"
            f"  (repeats {lo:.2f}-{hi:.2f})"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"online": rows, "shielded_env": shielded}, f, indent=2)


if __name__ == "__main__":
    main()
