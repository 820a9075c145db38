"""Smoke test of benchmarks/bench_env.py with a tiny budget (no assertion on speed)."""

import importlib.util
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_bench_env_runs_and_writes_json(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_env", ROOT / "benchmarks" / "bench_env.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.setattr(bench, "CONFIGS", (("rvo-pair-si", 2), ("circle-swap", 10)))
    rows = bench.run(batch=4, repeats=1, dict_steps=50)
    assert [r["n_agents"] for r in rows] == [2, 10]
    assert all(r["dict_env_steps_per_s"] > 0 and r["core_agent_steps_per_s"] > 0 for r in rows)


def test_bench_env_cli_help():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_env.py"), "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--json" in out.stdout
