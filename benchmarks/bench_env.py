"""Environment speed: env-steps/s through the dict API, agent-steps/s through BatchedCore.

Configurations: ``rvo-pair-si`` (N = 2) and ``circle-swap`` with N = 2, 10, 50. The dict API
runs one environment with random controls (pre-drawn, so drawing them is not timed), resetting
when an episode ends; the batched core steps ``B`` environments at once (default ``B = 256``).
Figures are medians of several repeats.

Run: ``python benchmarks/bench_env.py [--json PATH] [--batch B] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from rebar_env import BatchedCore, make_scenario, parallel_env

CONFIGS = (("rvo-pair-si", 2), ("circle-swap", 2), ("circle-swap", 10), ("circle-swap", 50))


def _scenario_kwargs(name: str, n: int) -> dict:
    return {} if name == "rvo-pair-si" else {"n_agents": n}


def dict_api_steps_per_second(name: str, n: int, steps: int, repeats: int) -> float:
    """Median env-steps/s of ``RebarParallelEnv.step`` (B = 1) with random controls."""
    env = parallel_env(name, **_scenario_kwargs(name, n))
    rng = np.random.default_rng(0)
    high = env.system.u_high
    pool = [
        {a: rng.uniform(-1.2, 1.2, size=2) * high[i] for i, a in enumerate(env.possible_agents)}
        for _ in range(64)
    ]
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        start = time.perf_counter()
        for k in range(steps):
            env.step(pool[k & 63])
            if not env.agents:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def core_agent_steps_per_second(name: str, n: int, batch: int, steps: int, repeats: int) -> float:
    """Median agent-steps/s (``B * N`` per call) of ``BatchedCore.step``, resets included."""
    core = BatchedCore(make_scenario(name, **_scenario_kwargs(name, n)), batch, rng=0)
    rng = np.random.default_rng(0)
    pool = [rng.uniform(-1.2, 1.2, size=(batch, n, 2)) * core.system.u_high for _ in range(8)]
    rates = []
    for r in range(repeats):
        core.reset(rng=r)
        start = time.perf_counter()
        for k in range(steps):
            core.step(pool[k & 7])
            done = core.terminated | core.truncated
            if done.any():
                core.reset(mask=done)
        rates.append(steps * batch * n / (time.perf_counter() - start))
    return statistics.median(rates)


def run(batch: int = 256, repeats: int = 5, dict_steps: int = 5000) -> list[dict]:
    """Measure every configuration; one row per (scenario, N)."""
    rows = []
    for name, n in CONFIGS:
        core_steps = max(20, 200_000 // (batch * n))
        rows.append(
            {
                "scenario": name,
                "n_agents": n,
                "dict_env_steps_per_s": dict_api_steps_per_second(
                    name, n, max(200, dict_steps // max(1, n // 2)), repeats
                ),
                "core_agent_steps_per_s": core_agent_steps_per_second(
                    name, n, batch, core_steps, repeats
                ),
                "batch": batch,
                "repeats": repeats,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--batch", type=int, default=256, help="B of the batched core")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = run(batch=args.batch, repeats=args.repeats)
    print(f"{'scenario':<12} {'N':>3} {'dict API env-steps/s':>21} {'core agent-steps/s':>19}")
    for r in rows:
        print(
            f"{r['scenario']:<12} {r['n_agents']:>3} {r['dict_env_steps_per_s']:>21,.0f} "
            f"{r['core_agent_steps_per_s']:>19,.0f}"
        )
    print(f"batched core: B = {args.batch}; medians of {args.repeats}; load average {load:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": rows, "load_average": load}, f, indent=2)


if __name__ == "__main__":
    main()
