"""ReBAR-MA at scale (:mod:`shield.verify.run`, ``backends``, ``cache``): backends, resume, cache,
``--pairs``.

Small policies (one hidden layer of 4 ReLUs reading the joint state of ``circle-swap`` with three
agents) keep each pair well under a second; 8 directions. The serial run in this process is the
reference every other path is compared with.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import load_certificate, strip_timings
from shield.errors import InputError
from shield.network import ReLUNetwork, save_network
from shield.verify.backends import verify_pairs
from shield.verify.cache import PairCache, pair_cache_key
from shield.verify.inputs import parse_pairs
from shield.verify.options import VerifyOptions
from shield.verify.rebar import verify_pair
from shield.verify.run import run_verification
from shield.verify.search import IMPLIED_TOL
from training.cli import main

N = 3
K = 8
ROOT = Path(__file__).resolve().parents[2]


def tiny_net(seed: int, dim: int, hidden: int = 4) -> ReLUNetwork:
    """A small random ReLU policy over the joint state (most neurons stable over X)."""
    r = np.random.default_rng(seed)
    return ReLUNetwork(
        (r.normal(0.0, 0.05, (hidden, dim)), r.normal(0.0, 0.5, (2, hidden))),
        (r.normal(0.0, 1.0, hidden), np.zeros(2)),
        source=f"tiny-{seed}",
    )


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """System, networks, their files, directions, and the serial reference certificate."""
    root = tmp_path_factory.mktemp("parallel")
    system = make_scenario("circle-swap", n_agents=N).system
    nets = [tiny_net(10 + a, system.joint_state_dim) for a in range(N)]
    paths = [str(save_network(net, root / f"agent_{a}.npz")) for a, net in enumerate(nets)]
    D = unit_directions(K)
    ref = run_verification(system, nets, paths, D, root / "serial.json", backend="serial")
    return {"root": root, "system": system, "nets": nets, "paths": paths, "D": D, "ref": ref}


def _strip(cert) -> dict:
    return strip_timings(cert)


def _assert_same_sets(cert, ref) -> None:
    """``cert`` holds the sets of ``ref`` as a run on worker processes gives them: everything but
    the steps is equal; each offset is a dual bound from other MILP starts (and a direction may be
    implied in one run, solved in the other), so offsets agree to the implied tolerance and the
    witnesses (the best members each run found) may differ."""
    a, b = _strip(cert), _strip(ref)
    steps_a = [p.pop("steps") for p in a["pairs"]]
    steps_b = [p.pop("steps") for p in b["pairs"]]
    assert a == b
    for sa, sb in zip(steps_a, steps_b, strict=True):
        for x, y in zip(sa, sb, strict=True):
            assert x["empty"] == y["empty"] and x["verified_safe"] == y["verified_safe"]
            np.testing.assert_allclose(np.array(x["offsets"], float), np.array(y["offsets"], float),
                                       atol=IMPLIED_TOL + 1e-6)  # fmt: skip


# -- --pairs -------------------------------------------------------------------------------------


def test_parse_pairs_valid():
    assert parse_pairs(None, 4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert parse_pairs("all", 3) == [(0, 1), (0, 2), (1, 2)]
    assert parse_pairs("2-3,0-1", 4) == [(0, 1), (2, 3)]  # system order
    assert parse_pairs(" 0-3 , 1-2", 4) == [(0, 3), (1, 2)]


@pytest.mark.parametrize(
    "spec, message",
    [
        ("", "empty item"),
        ("0-1,", "empty item"),
        ("0:1", "is not I-J"),
        ("a-b", "is not I-J"),
        ("0-1-2", "is not I-J"),
        ("-1-2", "is not I-J"),
        ("0-4", "agent 4 in '0-4' does not exist"),
        ("1-1", "with itself"),
        ("2-1", "as '1-2'"),
        ("0-1,0-1", "listed twice"),
    ],
)
def test_parse_pairs_errors(spec, message):
    with pytest.raises(InputError) as err:
        parse_pairs(spec, 4)
    assert err.value.field == "pairs" and message in str(err.value)


def test_cli_rejects_bad_pairs(setup, tmp_path, capsys):
    rc = main(["verify", "--scenario", "circle-swap", "--n-agents", str(N), "--policies",
               *setup["paths"], "--directions", str(K), "--pairs", "0-7", "--out",
               str(tmp_path / "c.json"), "--no-cache"])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "--pairs" in err and "agent 7" in err
    assert not (tmp_path / "c.json").exists()


# -- backends ------------------------------------------------------------------------------------


def test_serial_reference_is_a_complete_certificate(setup):
    ref = setup["ref"]
    cert = load_certificate(setup["root"] / "serial.json")
    assert cert.pairs == setup["system"].pairs and cert.complete
    assert ref.pairs("computed") == setup["system"].pairs
    # the same offsets as verify_pair itself
    direct = verify_pair(setup["system"], setup["nets"], 0, 2, setup["D"])
    assert list(cert.pair(0, 2).steps[0].offsets) == direct.steps[0].offsets


def test_process_pool_gives_the_serial_certificate(setup, tmp_path):
    rep = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"],
                           tmp_path / "pool.json", backend="process", workers=2)  # fmt: skip
    assert rep.workers == 2 and rep.pairs("computed") == setup["system"].pairs
    on_disk = json.loads((tmp_path / "pool.json").read_text())
    assert [p["agents"] for p in on_disk["pairs"]] == [[0, 1], [0, 2], [1, 2]]
    _assert_same_sets(on_disk, setup["ref"].certificate)


def test_verify_pairs_subset_any_order(setup):
    out = verify_pairs(setup["system"], setup["nets"], setup["D"], [(1, 2), (0, 1)],
                       backend="process", workers=2)  # fmt: skip
    assert list(out) == [(0, 1), (1, 2)]
    ref = {e.agents: e for e in setup["ref"].certificate.entries}
    for pair, entry in out.items():
        np.testing.assert_allclose(np.array(entry.steps[0].offsets, float),
                                   np.array(ref[pair].steps[0].offsets, float),
                                   atol=IMPLIED_TOL + 1e-6)  # fmt: skip


@pytest.mark.slow
def test_ray_gives_the_serial_certificate(setup, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        rep = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"],
                               tmp_path / "ray.json", backend="ray")  # fmt: skip
        assert ray.is_initialized()  # a Ray it did not start is left running
    finally:
        ray.shutdown()
    assert rep.pairs("computed") == setup["system"].pairs
    assert _strip(load_certificate(tmp_path / "ray.json")) == _strip(setup["ref"].certificate)


# -- resume --------------------------------------------------------------------------------------


def test_resume_after_a_partial_run_recomputes_nothing(setup, tmp_path):
    out = tmp_path / "cert.json"
    first = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"], out,
                             pairs=[(0, 2)], backend="serial")  # fmt: skip
    partial = load_certificate(out)
    assert partial.pairs == [(0, 2)] and not partial.complete and not partial.verified_safe
    rep = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"], out,
                           resume=True, backend="process", workers=2)  # fmt: skip
    assert rep.pairs("resumed") == [(0, 2)]
    assert rep.pairs("computed") == [(0, 1), (1, 2)]
    final = load_certificate(out)
    # the resumed pair is the very entry of the first run (its timings too)
    assert final.pair(0, 2).to_dict() == first.certificate.entries[0].to_dict()
    assert final.complete
    _assert_same_sets(final, setup["ref"].certificate)
    # resuming a complete certificate computes nothing
    again = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"], out,
                             resume=True)  # fmt: skip
    assert again.count("resumed") == 3 and again.count("computed") == 0


def test_killed_run_keeps_finished_pairs_and_resumes(setup, tmp_path):
    out = tmp_path / "cert.json"
    cmd = [sys.executable, "-m", "training.cli", "verify", "--scenario", "circle-swap",
           "--n-agents", str(N), "--policies", *setup["paths"], "--directions", str(K),
           "--out", str(out), "--backend", "serial", "--no-cache", "--no-progress"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and json.loads(out.read_text())["pairs"]:
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    killed = load_certificate(out)  # atomic writes: always a valid file
    done = killed.pairs
    assert 1 <= len(done) <= 2, "the run should have been killed after its first pair"
    before = {p: killed.pair(*p).to_dict() for p in done}
    rep = run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"], out,
                           resume=True, backend="serial")  # fmt: skip
    assert rep.pairs("resumed") == done
    assert sorted(rep.pairs("computed") + done) == setup["system"].pairs
    final = load_certificate(out)
    assert all(final.pair(*p).to_dict() == before[p] for p in done)
    assert _strip(final) == _strip(setup["ref"].certificate)


def test_interrupted_pool_keeps_finished_pairs(setup, tmp_path, monkeypatch):
    """A KeyboardInterrupt (Ctrl-C) in the parent stops the workers and keeps what finished."""
    import shield.verify.run as run

    out = tmp_path / "cert.json"
    real = run.write_certificate
    writes = []

    def write_then_interrupt(path, cert):
        real(path, cert)
        writes.append(len(cert.entries))
        if len(cert.entries) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(run, "write_certificate", write_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_verification(setup["system"], setup["nets"], setup["paths"], setup["D"], out,
                         backend="process", workers=2)  # fmt: skip
    monkeypatch.undo()
    cert = load_certificate(out)
    assert len(cert.pairs) == 1 and writes == [1]  # nothing is written before a pair is done
    assert not [p for p in __import__("multiprocessing").active_children()
                if p.name.startswith("rebar-verify-worker")]  # fmt: skip


def test_resume_refuses_another_verification(setup, tmp_path):
    out = tmp_path / "cert.json"
    shutil.copy(setup["root"] / "serial.json", out)
    system, nets, paths, D = setup["system"], setup["nets"], setup["paths"], setup["D"]
    other_nets = list(nets)
    other_nets[1] = tiny_net(99, system.joint_state_dim)
    with pytest.raises(ValueError, match="another policy of agent 1"):
        run_verification(system, other_nets, paths, D, out, resume=True)
    with pytest.raises(ValueError, match="other directions"):
        run_verification(system, nets, paths, unit_directions(K + 1), out, resume=True)
    with pytest.raises(ValueError, match="option steps=1, this run 2"):
        run_verification(system, nets, paths, D, out, resume=True, options=VerifyOptions(steps=2))
    wider = make_scenario("circle-swap", n_agents=N, eps=[0.2, 0.2, 0.0, 0.0]).system
    with pytest.raises(ValueError, match="another system"):
        run_verification(wider, nets, paths, D, out, resume=True)
    # nothing was touched
    assert (setup["root"] / "serial.json").read_text() == out.read_text()


def test_cli_pairs_then_resume(setup, tmp_path, capsys):
    out = tmp_path / "cert.json"
    base = ["verify", "--scenario", "circle-swap", "--n-agents", str(N), "--policies",
            *setup["paths"], "--directions", str(K), "--out", str(out), "--no-cache",
            "--no-progress", "--workers", "2"]  # fmt: skip
    assert main([*base, "--pairs", "1-2"]) == 0
    text = capsys.readouterr().out
    assert "pairs: 1/3 in the certificate (1 computed" in text and "incomplete" in text
    assert main([*base, "--resume"]) == 0
    text = capsys.readouterr().out
    assert "(2 computed, 0 cached, 1 resumed)" in text
    _assert_same_sets(load_certificate(out), setup["ref"].certificate)
    # a certificate for other policies is refused with a clear error
    other = tmp_path / "other.npz"
    save_network(tiny_net(77, setup["system"].joint_state_dim), other)
    policies = [setup["paths"][0], str(other), setup["paths"][2]]
    bad = ["verify", "--scenario", "circle-swap", "--n-agents", str(N), "--policies", *policies,
           "--directions", str(K), "--out", str(out), "--no-cache", "--resume"]  # fmt: skip
    assert main(bad) == 2
    assert "another policy of agent 1" in capsys.readouterr().err


# -- cache ---------------------------------------------------------------------------------------


def test_cache_key_is_role_sensitive(setup):
    system, D = setup["system"], setup["D"]
    same = [setup["nets"][0]] * N  # one policy for everyone: the pairs are still different MILPs
    keys = {pair_cache_key(system, same, i, j, D, VerifyOptions()) for i, j in system.pairs}
    assert len(keys) == len(system.pairs)
    k = pair_cache_key(system, setup["nets"], 0, 1, D, VerifyOptions())
    assert k != pair_cache_key(system, setup["nets"], 0, 1, D, VerifyOptions(steps=2))
    assert k != pair_cache_key(system, setup["nets"], 0, 1, unit_directions(K + 1),
                               VerifyOptions())  # fmt: skip
    changed = list(setup["nets"])
    changed[2] = tiny_net(5, system.joint_state_dim)
    assert k == pair_cache_key(system, changed, 0, 1, D, VerifyOptions())


def test_other_policies_do_not_enter_a_pair(setup):
    """What the cache key relies on: the pair MILP reads the policies of i and j only."""
    system, D = setup["system"], setup["D"]
    changed = list(setup["nets"])
    changed[2] = tiny_net(5, system.joint_state_dim)
    res = verify_pair(system, changed, 0, 1, D).entry().to_dict()
    ref = setup["ref"].certificate.entries[0].to_dict()
    assert ref["agents"] == [0, 1]
    assert _strip({"pairs": [res]}) == _strip({"pairs": [ref]})


def test_cache_hits_identical_pairs_and_misses_changed_policies(setup, tmp_path):
    system, nets, paths, D = setup["system"], setup["nets"], setup["paths"], setup["D"]
    cache = PairCache(tmp_path / "cache")
    first = run_verification(system, nets, paths, D, tmp_path / "a.json", cache=cache,
                             backend="serial")  # fmt: skip
    assert first.count("computed") == 3
    files = sorted((tmp_path / "cache").rglob("*.json"))
    assert len(files) == 3
    entry = json.loads(files[0].read_text())
    assert entry["key_fields"]["system_hash"] == system.content_hash()
    # identical pairs: all from the cache, same certificate, timings included
    second = run_verification(system, nets, paths, D, tmp_path / "b.json", cache=cache,
                              backend="process", workers=2)  # fmt: skip
    assert second.count("cached") == 3 and second.count("computed") == 0
    assert second.certificate.to_dict()["pairs"] == first.certificate.to_dict()["pairs"]
    # agent 2 retrained: exactly the pairs involving it are recomputed
    changed = list(nets)
    changed[2] = tiny_net(5, system.joint_state_dim)
    third = run_verification(system, changed, paths, D, tmp_path / "c.json", cache=cache,
                             backend="serial")  # fmt: skip
    assert third.pairs("cached") == [(0, 1)]
    assert third.pairs("computed") == [(0, 2), (1, 2)]
    assert third.certificate.policies[2].sha256 == changed[2].sha256()
    # other options: a miss
    fourth = run_verification(system, nets, paths, D, tmp_path / "d.json", cache=cache,
                              pairs=[(0, 1)], options=VerifyOptions(obbt=False))  # fmt: skip
    assert fourth.pairs("computed") == [(0, 1)]


def test_damaged_cache_entry_is_a_miss(setup, tmp_path):
    system, nets, paths, D = setup["system"], setup["nets"], setup["paths"], setup["D"]
    cache = PairCache(tmp_path / "cache")
    run_verification(system, nets, paths, D, tmp_path / "a.json", cache=cache, pairs=[(0, 1)])
    key = pair_cache_key(system, nets, 0, 1, D, VerifyOptions())
    path = cache.path(key)
    data = json.loads(path.read_text())
    data["pair"]["verified_safe"] = not data["pair"]["verified_safe"]  # now inconsistent
    path.write_text(json.dumps(data))
    rep = run_verification(system, nets, paths, D, tmp_path / "b.json", cache=cache,
                           pairs=[(0, 1)])  # fmt: skip
    assert rep.pairs("computed") == [(0, 1)] and rep.notes
    path.write_text("{not json")
    rep = run_verification(system, nets, paths, D, tmp_path / "c.json", cache=cache,
                           pairs=[(0, 1)])  # fmt: skip
    assert rep.pairs("computed") == [(0, 1)]
    assert cache.get(key, (0, 1)) is not None  # rewritten by the last run
    assert cache.get(key, (0, 2)) is None  # an entry for another pair is not returned


def test_bad_inputs_are_named(setup):
    system, nets, D = setup["system"], setup["nets"], setup["D"]
    with pytest.raises(ValueError, match="backend"):
        verify_pairs(system, nets, D, backend="threads")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="workers"):
        verify_pairs(system, nets, D, workers=0)
    with pytest.raises(ValueError, match="pairs"):
        verify_pairs(system, nets, D, pairs=[(1, 0)])
    with pytest.raises(ValueError, match="networks"):
        verify_pairs(system, nets[:2], D)
    with pytest.raises(ValueError, match="steps"):
        VerifyOptions(steps=0)
    with pytest.raises(ValueError, match="time_limit"):
        VerifyOptions(time_limit=-1.0)


def test_worker_refuses_another_verifier_version(setup):
    """A worker that imported other verifier sources than its parent does not compute the pair."""
    import shield.verify.backends as backends

    ctx = backends._Context(setup["system"], tuple(setup["nets"]), setup["D"], VerifyOptions(),
                            source_hash="0" * 64)  # fmt: skip
    with pytest.raises(RuntimeError, match="another version of the verifier"):
        backends._solve(ctx, 0, 1, None)
    ok = backends._Context(setup["system"], tuple(setup["nets"]), setup["D"], VerifyOptions(),
                           source_hash=backends.verifier_source_hash())  # fmt: skip
    assert backends._solve(ok, 0, 1, None).agents == (0, 1)


def test_cache_key_covers_every_module_the_verifier_imports():
    """The source hash is computed from the import graph: every module of shield/verify/ is in it,
    and so is every module of shield/ and rebar_env/ loaded in a fresh process that verifies a
    pair; the runtime shield is not (it cannot change a pair)."""
    from shield.verify.cache import verifier_sources

    files = {p.relative_to(ROOT).as_posix() for p in verifier_sources()}
    verify_dir = sorted((ROOT / "shield" / "verify").glob("*.py"))
    assert {p.relative_to(ROOT).as_posix() for p in verify_dir} <= files
    assert "shield/verify/pieces.py" in files and "rebar_env/system.py" in files
    assert not any(f.startswith("shield/runtime/") for f in files)
    code = (
        "import sys, numpy as np\n"
        "from rebar_env import make_scenario, unit_directions\n"
        "from shield.network import ReLUNetwork\n"
        "from shield.verify.rebar import verify_pair\n"
        "s = make_scenario('rvo-pair-si').system\n"
        "n = ReLUNetwork((np.full((3, 8), 0.1), np.ones((2, 3))), (np.zeros(3), np.zeros(2)))\n"
        "verify_pair(s, [n, n], 0, 1, unit_directions(4))\n"
        "print('\\n'.join(m.__file__ for m in list(sys.modules.values())\n"
        "                if getattr(m, '__file__', None)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True).stdout
    loaded = {Path(f).resolve() for f in out.split()}
    ours = {p.relative_to(ROOT).as_posix() for p in loaded
            if p.is_relative_to(ROOT / "shield") or p.is_relative_to(ROOT / "rebar_env")}
    assert ours and ours <= files, sorted(ours - files)
