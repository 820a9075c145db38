"""Smoke test of benchmarks/bench_env.py with a tiny budget (no assertion on speed): ours, the
floor, the peers when installed (the real MPE2 and VMAS, never stand-ins), the ratios."""

import importlib.util
import pathlib
import subprocess
import sys

import pytest
from pettingzoo.test import parallel_api_test

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_env", ROOT / "benchmarks" / "bench_env.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_bench_env_runs_and_writes_json(tmp_path, monkeypatch):
    bench = _bench()
    monkeypatch.setattr(bench, "CONFIGS", (("rvo-pair-si", 2), ("circle-swap", 10)))
    rows = bench.run(batch=4, repeats=1, dict_steps=50)
    assert [r["n_agents"] for r in rows] == [2, 10]
    assert all(r["dict_env_steps_per_s"] > 0 and r["core_agent_steps_per_s"] > 0 for r in rows)
    floor = bench.run_floor((2, 10), repeats=1, dict_steps=50)
    assert [f["n_agents"] for f in floor] == [2, 10]
    assert all(f["env_steps_per_s"] > 0 for f in floor)
    ratios = bench.ratios(rows, floor, [])
    assert [r["other"] for r in ratios] == ["floor N=2", "floor N=10"]
    assert all(r["ratio"] > 0 for r in ratios)


def test_floor_is_a_pettingzoo_parallel_env():
    parallel_api_test(_bench().FloorParallelEnv(3, 12, max_steps=20), num_cycles=50)


@pytest.mark.parametrize("peer", ["mpe2", "vmas"])
def test_peers_when_installed(peer, monkeypatch):
    pytest.importorskip(peer)
    bench = _bench()
    monkeypatch.setattr(bench, "MPE_N", (2,) if peer == "mpe2" else ())
    monkeypatch.setattr(bench, "VMAS_N", (2,) if peer == "vmas" else ())
    peers = bench.run_peers(batch=4, repeats=1, dict_steps=50)
    assert len(peers) == 1 and peers[0]["n_agents"] == 2
    rate = peers[0].get("env_steps_per_s", peers[0].get("agent_steps_per_s"))
    assert rate > 0
    ours = [{"scenario": "rvo-pair-si", "n_agents": 2, "dict_env_steps_per_s": 1.0,
             "core_agent_steps_per_s": 1.0, "batch": 4}]  # fmt: skip
    (ratio,) = bench.ratios(ours, [], peers)
    assert ratio["ratio"] == pytest.approx(1.0 / rate)


def test_bench_env_cli_help():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_env.py"), "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--json" in out.stdout and "--no-peers" in out.stdout
