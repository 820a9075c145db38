"""Online check speed: microseconds per pair and per env step, both backends, N = 2, 10, 50.

The RBPOAs are synthetic (each pair's collision box grown by the largest one-step displacement,
40 directions), which costs the check exactly what a real certificate of that size costs.
Run: ``python benchmarks/bench_online.py [--json PATH]``. Figures are medians of repeats.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from rebar_env import Polygon, make_scenario, unit_directions
from shield.online import OnlineChecker, PairSets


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
                "highs_us_per_pair": 1e6 * highs / (n_lp * n_pairs),
                "batch": batch,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--batch", type=int, default=1000)
    args = parser.parse_args()
    rows = run(batch=args.batch)
    print(f"{'N':>4} {'pairs':>6} {'exact batched':>15} {'exact/step':>12} {'HiGHS/pair':>12}")
    for r in rows:
        print(
            f"{r['n_agents']:>4} {r['pairs']:>6} {r['exact_batched_us_per_pair']:>12.3f} us "
            f"{r['exact_us_per_step']:>9.1f} us {r['highs_us_per_pair']:>9.1f} us"
        )
    print("paper (Gurobi LP): 1400 us per pair")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"online": rows}, f, indent=2)


if __name__ == "__main__":
    main()
