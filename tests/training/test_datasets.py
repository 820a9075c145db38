"""Datasets: shapes, determinism, labels inside U, file round trip, bad files."""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.experts import make_expert
from rebar_env.scenarios import make_scenario
from training.datasets import Dataset, collect_rollouts, collect_uniform, load_dataset


@pytest.fixture(scope="module")
def pair():
    return make_scenario("rvo-pair-si")


def test_uniform_shapes_domain_and_labels(pair):
    ds = collect_uniform(pair, "rvo", 3000, seed=1, chunk_size=1000, progress=False)
    assert ds.obs.shape == (3000, 1, 8) and ds.obs.dtype == np.float32
    assert ds.actions.shape == (3000, 2, 2) and ds.actions.dtype == np.float32
    lo, hi = pair.system.x_low.reshape(-1), pair.system.x_high.reshape(-1)
    assert np.all(ds.obs[:, 0] >= lo - 1e-6) and np.all(ds.obs[:, 0] <= hi + 1e-6)
    # positions cover the domain (uniform), not only the start region
    assert ds.obs[:, 0, 0].min() < 1.0 and ds.obs[:, 0, 0].max() > 9.0
    u = ds.actions
    assert np.all(u >= pair.system.u_low - 1e-6) and np.all(u <= pair.system.u_high + 1e-6)
    # labels are the expert on the stored observation
    expert = make_expert("rvo", pair)
    again = expert(ds.joint_obs()[:200])
    np.testing.assert_allclose(ds.actions[:200], again, atol=1e-6)
    assert ds.meta["scenario"] == "rvo-pair-si" and ds.meta["expert"] == "rvo"
    assert ds.meta["seed"] == 1 and ds.meta["n_samples"] == 3000


def test_uniform_is_deterministic(pair):
    a = collect_uniform(pair, "rvo", 1500, seed=7, chunk_size=500, progress=False)
    b = collect_uniform(pair, "rvo", 1500, seed=7, chunk_size=500, progress=False)
    c = collect_uniform(pair, "rvo", 1500, seed=8, chunk_size=500, progress=False)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.obs, c.obs)


def test_measurement_vs_state_labels(pair):
    y = collect_uniform(pair, "rvo", 500, seed=3, progress=False)
    x = collect_uniform(pair, "rvo", 500, seed=3, label="state", progress=False)
    np.testing.assert_array_equal(y.obs, x.obs)  # same draws, only the label differs
    assert not np.allclose(y.actions, x.actions)
    with pytest.raises(ValueError, match="label"):
        collect_uniform(pair, "rvo", 10, label="truth", progress=False)


def test_independent_measurements_give_one_view_per_agent():
    s = make_scenario("rvo-pair-si", measurement="independent")
    ds = collect_uniform(s, "rvo", 200, seed=0, progress=False)
    assert ds.obs.shape == (200, 2, 8)
    assert not np.array_equal(ds.obs[:, 0], ds.obs[:, 1])
    x0, _ = ds.agent_data(0)
    x1, _ = ds.agent_data(1)
    np.testing.assert_array_equal(x1, ds.obs[:, 1])
    assert x0.shape == (200, 8)


def test_rollout_states(pair):
    ds = collect_rollouts(pair, "rvo", 8, seed=0, batch_size=4, progress=False)
    assert ds.obs.shape[1:] == (1, 8) and ds.actions.shape[1:] == (2, 2)
    # every episode contributes between 1 and max_steps states
    assert 8 <= len(ds) <= 8 * pair.max_steps
    # rollout states stay near the two agents' paths: start region is visited
    assert np.any(np.abs(ds.obs[:, 0, 0] - 1.0) < 0.8)
    again = collect_rollouts(pair, "rvo", 8, seed=0, batch_size=4, progress=False)
    np.testing.assert_array_equal(ds.obs, again.obs)
    both = ds.concat(again)
    assert len(both) == 2 * len(ds) and len(both.meta["sources"]) == 2


def test_save_load_roundtrip_and_atomic(tmp_path, pair):
    ds = collect_uniform(pair, "rvo", 300, seed=0, progress=False)
    path = ds.save(tmp_path / "d.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temp file left behind
    back = load_dataset(path, pair)
    np.testing.assert_array_equal(back.obs, ds.obs)
    np.testing.assert_array_equal(back.actions, ds.actions)
    assert back.meta["seed"] == 0 and back.meta["n_samples"] == 300


def test_bad_dataset_files(tmp_path, pair):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_dataset(tmp_path / "nope.npz")
    np.savez(tmp_path / "w.npz", W0=np.zeros((2, 8)))
    with pytest.raises(ValueError, match="w.npz.*not a dataset"):
        load_dataset(tmp_path / "w.npz")
    ten = make_scenario("vector-field-10")
    ds = Dataset(np.zeros((5, 1, 8)), np.zeros((5, 2, 2)), {"scenario": "rvo-pair-si"})
    ds.save(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="d.npz.*10 agents"):
        load_dataset(tmp_path / "d.npz", ten)
    with pytest.raises(ValueError, match="collected on 'rvo-pair-si'"):
        load_dataset(tmp_path / "d.npz", make_scenario("static-obstacle"))
    with pytest.raises(ValueError, match="expert"):
        collect_uniform(pair, "potential", 10, progress=False)


def test_interrupted_write_keeps_the_previous_dataset(tmp_path, pair, monkeypatch):
    old = collect_uniform(pair, "rvo", 100, seed=0, progress=False)
    path = old.save(tmp_path / "d.npz")
    new = collect_uniform(pair, "rvo", 200, seed=1, progress=False)
    import training.io as io

    def partial_then_interrupt(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip file")
        raise KeyboardInterrupt

    monkeypatch.setattr(io.np, "savez", partial_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        new.save(path)
    monkeypatch.undo()
    back = load_dataset(path, pair)
    np.testing.assert_array_equal(back.obs, old.obs)
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]
