"""The job scheduler of the verifier: every worker used, dead workers replaced, errors named."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.errors import WorkerError
from shield.verify.backends import verify_pairs
from shield.verify.rebar import verify_pair
from shield.verify.scheduler import Call, ScheduleStats, drive_here, run_pair_jobs
from shield.verify.search import IMPLIED_TOL

from .test_search import _small_nets


def _die_once(marker: str) -> int:
    """A job that kills its worker the first time it runs (as an out-of-memory kill would)."""
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        os._exit(9)
    return 42


def _always_die() -> None:
    os._exit(9)


def _fail(x: int) -> None:
    raise ValueError(f"bad value {x}")


def _calls(*calls: Call):
    """A pair job of calls only; returns their results."""
    out = []
    for call in calls:
        out.append((yield call))
    return out


def test_single_pair_uses_every_worker():
    """One pair on two workers: both worker processes solved MILPs of its step (the scheduler's
    own record and the certificate's profile), and the offsets are the serial ones."""
    system = make_scenario("rvo-pair-si").system
    nets = _small_nets(np.random.default_rng(8), system.joint_state_dim)
    D = unit_directions(8)
    stats = ScheduleStats()
    out = verify_pairs(system, nets, D, backend="process", workers=2, stats=stats)
    step = out[(0, 1)].steps[0]
    assert stats.processes == 2 and os.getpid() not in stats.pids
    assert step.profile is not None and step.profile.processes == 2
    serial = verify_pair(system, nets, 0, 1, D).steps[0]
    assert serial.profile.processes == 1
    np.testing.assert_allclose(np.array(step.offsets, float), np.array(serial.offsets, float),
                               atol=IMPLIED_TOL + 1e-6)  # fmt: skip


def test_many_pairs_finish_in_order_of_start_and_all_arrive():
    """Three pairs on two workers: every pair arrives once, each with its own sets."""
    system = make_scenario("circle-swap", n_agents=3).system
    rng = np.random.default_rng(3)
    nets = _small_nets(rng, system.joint_state_dim, n=3)
    D = unit_directions(8)
    seen = []
    stats = ScheduleStats()
    out = verify_pairs(system, nets, D, backend="process", workers=2, stats=stats,
                       on_pair=lambda pair, entry: seen.append(pair))  # fmt: skip
    assert sorted(seen) == system.pairs and list(out) == system.pairs
    assert stats.processes == 2
    for (i, j), entry in out.items():
        serial = verify_pair(system, nets, i, j, D).steps[0]
        np.testing.assert_allclose(np.array(entry.steps[0].offsets, float),
                                   np.array(serial.offsets, float), atol=IMPLIED_TOL + 1e-6)


def test_dead_worker_is_replaced_and_its_job_retried(tmp_path):
    marker = tmp_path / "died"
    results = {}
    stats = run_pair_jobs([("a", lambda: _calls(Call(_die_once, (str(marker),)),
                                                Call(int, ("7",))))],
                          2, results.__setitem__, source_hash="", start_here=False)  # fmt: skip
    assert marker.exists()  # the first worker died running it
    assert results == {"a": [42, 7]} and stats.retried == 1
    assert int(marker.read_text()) not in stats.pids


def test_job_that_kills_two_workers_stops_the_run():
    with pytest.raises(WorkerError, match=r"pair b, step 0: its bounds killed 2 worker"):
        run_pair_jobs([("b", lambda: _calls(Call(_always_die, ())))], 2, lambda k, v: None,
                      source_hash="", start_here=False)  # fmt: skip


def test_job_error_names_pair_and_step():
    with pytest.raises(ValueError, match="bad value 3") as info:
        run_pair_jobs([("c", lambda: _calls(Call(int, ("1",)), Call(_fail, (3,))))], 2,
                      lambda k, v: None, source_hash="", start_here=False)  # fmt: skip
    assert any("pair c, step 1" in note for note in info.value.__notes__)
    assert drive_here(_calls(Call(int, ("5",)))) == [5]


def test_worker_refuses_another_verifier_version():
    """A worker that imported other verifier sources than its parent does no job."""
    with pytest.raises(WorkerError, match="another version of the verifier"):
        run_pair_jobs([("d", lambda: _calls(Call(int, ("1",))))], 1, lambda k, v: None,
                      source_hash="0" * 64, start_here=False)  # fmt: skip
