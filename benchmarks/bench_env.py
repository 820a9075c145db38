"""Environment speed: ours, a trivial floor and the peers, in one process run, with ratios.

Ours: env-steps/s through the dict API (one :class:`RebarParallelEnv`, random controls drawn
beforehand, reset when an episode ends) and agent-steps/s of ``BatchedCore`` (``B``
environments at once, default ``B = 256``) for ``rvo-pair-si``, ``rvo-pair-di`` (N = 2) and
``circle-swap`` with N = 2, 3, 10, 50.

The floor: :class:`FloorParallelEnv`, a PettingZoo parallel env that does nothing but build the
five dicts and one numpy update per step; no dict-API env can be faster, so ``ours / floor`` is
the share of the API's own cost that the env's work leaves.

The peers, when installed (the optional extra ``rebar-env[peers]``): MPE2's ``simple_spread``
(dict API, continuous actions, N = 2 and 3) beside our dict API, and VMAS's ``simple_spread``
(batched, CPU, one torch thread, no resets: its episodes never end) beside our batched core at
the same ``B`` and N. The work per step differs (MPE and VMAS simulate landmarks and contact
forces and build per-agent relative observations; we step exact linear dynamics, draw noise,
and test collision polygons), so the ratios compare throughput through each library's API, not
equal physics. Figures are medians of several repeats, all taken in this one process.

Run: ``python benchmarks/bench_env.py [--json PATH] [--batch B] [--repeats R] [--no-peers]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from rebar_env import BatchedCore, make_scenario, parallel_env

CONFIGS = (
    ("rvo-pair-si", 2),
    ("rvo-pair-di", 2),
    ("circle-swap", 2),
    ("circle-swap", 3),
    ("circle-swap", 10),
    ("circle-swap", 50),
)
MPE_N = (2, 3)
"""The sizes of MPE2's ``simple_spread`` (dict API)."""
VMAS_N = (2, 3, 10)
"""The sizes of VMAS's ``simple_spread`` (batched)."""


def _scenario_kwargs(name: str, n: int) -> dict:
    return {} if name.startswith("rvo-pair") else {"n_agents": n}


class FloorParallelEnv(ParallelEnv):
    """The floor of the dict API: per step one numpy update (the observations) and the five
    dicts, nothing else (actions are not even read). Episodes are truncated after
    ``max_steps``.

    :param n_agents: agents.
    :param obs_dim: size of each observation (float32).
    :param max_steps: episode length.
    """

    metadata: dict[str, Any] = {"name": "floor_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, n_agents: int = 2, obs_dim: int = 8, max_steps: int = 100) -> None:
        self.metadata = dict(type(self).metadata)
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.max_steps = max_steps
        box = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.observation_spaces = dict.fromkeys(self.possible_agents, box)
        self.action_spaces = dict.fromkeys(
            self.possible_agents, spaces.Box(-1.0, 1.0, (2,), np.float32)
        )
        self._obs = np.zeros((n_agents, obs_dim), dtype=np.float32)
        self._t = 0

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.agents = list(self.possible_agents)
        self._t = 0
        self._obs = np.zeros_like(self._obs)
        return dict(zip(self.agents, self._obs, strict=True)), {a: {} for a in self.agents}

    def step(self, actions: dict):
        self._t += 1
        self._obs = self._obs + np.float32(1e-3)  # the one numpy update
        agents = self.agents
        trunc = self._t >= self.max_steps
        out = (
            dict(zip(agents, self._obs, strict=True)),
            dict.fromkeys(agents, 0.0),
            dict.fromkeys(agents, False),
            dict.fromkeys(agents, trunc),
            {a: {} for a in agents},
        )
        if trunc:
            self.agents = []
        return out


def _dict_rate(env: Any, pool: list[dict], steps: int, repeats: int) -> float:
    """Median env-steps/s of ``env.step`` over pre-drawn action dicts, resetting when done."""
    rates = []
    n_pool = len(pool)
    for r in range(repeats):
        env.reset(seed=r)
        start = time.perf_counter()
        for k in range(steps):
            env.step(pool[k % n_pool])
            if not env.agents:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def dict_api_steps_per_second(name: str, n: int, steps: int, repeats: int) -> float:
    """Median env-steps/s of ``RebarParallelEnv.step`` (B = 1) with random controls."""
    env = parallel_env(name, **_scenario_kwargs(name, n))
    rng = np.random.default_rng(0)
    high = env.system.u_high
    pool = [
        {a: rng.uniform(-1.2, 1.2, size=2) * high[i] for i, a in enumerate(env.possible_agents)}
        for _ in range(64)
    ]
    return _dict_rate(env, pool, steps, repeats)


def floor_steps_per_second(n: int, steps: int, repeats: int) -> float:
    """Median env-steps/s of :class:`FloorParallelEnv` with ``n`` agents (observations ``4 n``)."""
    env = FloorParallelEnv(n, 4 * n)
    rng = np.random.default_rng(0)
    pool = [{a: rng.uniform(-1, 1, size=2) for a in env.possible_agents} for _ in range(64)]
    return _dict_rate(env, pool, steps, repeats)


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


def mpe_steps_per_second(n: int, steps: int, repeats: int) -> float | None:
    """Median env-steps/s of MPE2's ``simple_spread`` (dict API, continuous actions); ``None``
    when ``mpe2`` is not installed."""
    try:
        import mpe2
    except ImportError:
        return None
    spread = getattr(mpe2, "simple_spread_v4", None) or mpe2.simple_spread_v3  # mpe2 < 1.2: v3
    env = spread.parallel_env(N=n, max_cycles=25, continuous_actions=True)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pool = [
        {a: rng.uniform(0.0, 1.0, size=5).astype(np.float32) for a in env.possible_agents}
        for _ in range(64)
    ]
    return _dict_rate(env, pool, steps, repeats)


def vmas_agent_steps_per_second(n: int, batch: int, steps: int, repeats: int) -> float | None:
    """Median agent-steps/s of VMAS's ``simple_spread`` (``batch`` environments on the CPU, one
    torch thread, continuous actions); ``None`` when ``vmas`` is not installed."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        env = vmas.make_env("simple_spread", num_envs=batch, device="cpu",
                            continuous_actions=True, n_agents=n, seed=0)  # fmt: skip
        gen = torch.Generator().manual_seed(0)
        pool = [[torch.rand(batch, 2, generator=gen) * 2 - 1 for _ in range(n)] for _ in range(8)]
        rates = []
        for _ in range(repeats):
            env.reset()
            start = time.perf_counter()
            for k in range(steps):
                env.step(pool[k & 7])
            rates.append(steps * batch * n / (time.perf_counter() - start))
    finally:
        torch.set_num_threads(threads)
    return statistics.median(rates)


def run(batch: int = 256, repeats: int = 5, dict_steps: int = 5000) -> list[dict]:
    """Measure our env in every configuration; one row per (scenario, N)."""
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


def run_floor(ns: tuple[int, ...], repeats: int = 5, dict_steps: int = 5000) -> list[dict]:
    """The floor's env-steps/s for every ``N`` in ``ns``."""
    return [
        {"n_agents": n, "env_steps_per_s": floor_steps_per_second(
            n, max(200, dict_steps // max(1, n // 2)), repeats)}
        for n in ns
    ]  # fmt: skip


def run_peers(batch: int = 256, repeats: int = 5, dict_steps: int = 5000) -> list[dict]:
    """The installed peers' figures (a peer that is not installed is left out)."""
    rows = []
    for n in MPE_N:
        rate = mpe_steps_per_second(n, max(200, dict_steps // 2), repeats)
        if rate is not None:
            rows.append({"peer": "mpe2 simple_spread", "api": "dict", "n_agents": n,
                         "env_steps_per_s": rate})  # fmt: skip
    for n in VMAS_N:
        steps = max(20, min(dict_steps, 100_000 // (batch * n)))
        rate = vmas_agent_steps_per_second(n, batch, steps, repeats)
        if rate is not None:
            rows.append({"peer": "vmas simple_spread", "api": "batched", "n_agents": n,
                         "batch": batch, "agent_steps_per_s": rate})  # fmt: skip
    return rows


def ratios(ours: list[dict], floor: list[dict], peers: list[dict]) -> list[dict]:
    """``ours / other`` for every figure of ours that has a floor or peer figure at its N."""
    out = []
    floor_at = {f["n_agents"]: f["env_steps_per_s"] for f in floor}
    for r in ours:
        n, label = r["n_agents"], f"{r['scenario']} N={r['n_agents']}"
        if n in floor_at:
            out.append({"ours": label + " dict API", "other": f"floor N={n}",
                        "ratio": r["dict_env_steps_per_s"] / floor_at[n]})  # fmt: skip
        for p in peers:
            if p["n_agents"] != n:
                continue
            if p["api"] == "dict":
                value, mine = p["env_steps_per_s"], r["dict_env_steps_per_s"]
                what = " dict API"
            else:
                value, mine = p["agent_steps_per_s"], r["core_agent_steps_per_s"]
                what = f" core B={r['batch']}"
            out.append({"ours": label + what, "other": f"{p['peer']} N={n}",
                        "ratio": mine / value})  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--batch", type=int, default=256, help="B of the batched cores")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-peers", action="store_true", help="skip MPE2 and VMAS")
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = run(batch=args.batch, repeats=args.repeats)
    floor = run_floor(tuple(sorted({n for _, n in CONFIGS})), repeats=args.repeats)
    peers = [] if args.no_peers else run_peers(batch=args.batch, repeats=args.repeats)
    comparisons = ratios(rows, floor, peers)
    print(f"{'scenario':<12} {'N':>3} {'dict API env-steps/s':>21} {'core agent-steps/s':>19}")
    for r in rows:
        print(
            f"{r['scenario']:<12} {r['n_agents']:>3} {r['dict_env_steps_per_s']:>21,.0f} "
            f"{r['core_agent_steps_per_s']:>19,.0f}"
        )
    for f in floor:
        print(f"{'floor':<12} {f['n_agents']:>3} {f['env_steps_per_s']:>21,.0f}")
    for p in peers:
        dict_rate = f"{p['env_steps_per_s']:>21,.0f}" if p["api"] == "dict" else " " * 21
        core_rate = f" {p['agent_steps_per_s']:>19,.0f}" if p["api"] == "batched" else ""
        print(f"{p['peer']:<12} {p['n_agents']:>3} {dict_rate}{core_rate}")
    if not args.no_peers and not peers:
        print("peers: none installed (pip install -e '.[peers]')")
    print("ratios, ours / other (same process, same minutes):")
    for c in comparisons:
        print(f"  {c['ours']:<32} / {c['other']:<28} {c['ratio']:6.2f}x")
    print(f"batched cores: B = {args.batch}; medians of {args.repeats}; load average {load:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": rows, "floor": floor, "peers": peers, "ratios": comparisons,
                       "load_average": load}, f, indent=2)  # fmt: skip


if __name__ == "__main__":
    main()
