"""Trust nothing from disk (issue 20): mutated certificates, a poisoned cache, re-runs, locks.

One small real certificate (two ``circle-swap`` agents with tiny policies, 6 directions, two
steps, serial HiGHS: about a second) is verified once per module; every test mutates a copy.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rebar_env.geometry import unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import Certificate, check_policies, load_certificate
from shield.errors import InputError, ResumeError
from shield.network import ReLUNetwork, save_network
from shield.verify.cache import PairCache, pair_cache_key
from shield.verify.options import VerifyOptions
from shield.verify.run import _OutLock, partial_path, run_verification
from training.cli import main

ROOT = Path(__file__).resolve().parents[2]
K = 6


def _tiny(seed: int, dim: int) -> ReLUNetwork:
    r = np.random.default_rng(seed)
    return ReLUNetwork((r.normal(0.0, 0.05, (4, dim)), r.normal(0.0, 0.5, (2, 4))),
                       (r.normal(0.0, 1.0, 4), np.zeros(2)), source=f"tiny-{seed}")  # fmt: skip


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A verified certificate (2 steps, witnesses) with its policies on disk."""
    root = tmp_path_factory.mktemp("tamper")
    system = make_scenario("circle-swap", n_agents=2).system
    nets = [_tiny(10 + a, system.joint_state_dim) for a in range(2)]
    paths = [str(save_network(n, root / f"agent_{a}.npz")) for a, n in enumerate(nets)]
    out = root / "cert.json"
    rep = run_verification(system, nets, paths, unit_directions(K), out, backend="serial",
                           options=VerifyOptions(steps=2))  # fmt: skip
    data = json.loads(out.read_text())
    assert not data["verified_safe"] and data["pairs"][0]["steps"][0]["witnesses"][0] is not None
    return {"root": root, "system": system, "nets": nets, "paths": paths, "out": out,
            "data": data, "cert": rep.certificate}  # fmt: skip


def _meaning(cert: Certificate) -> tuple:
    """What a certificate claims: system, policies, directions, and per step its set."""
    steps = tuple(
        (e.agents, s.empty, s.verified_safe, tuple(s.offsets))
        for e in cert.entries for s in e.steps
    )  # fmt: skip
    return (cert.system.content_hash(), tuple(cert.policy_hashes), cert.directions.tobytes(),
            cert.verified_safe, cert.complete, steps)  # fmt: skip


# -- the validator: seeded fuzz -------------------------------------------------------------------

_VALUES = [None, True, False, 0, -1, 1, 10**40, 1e308, -1e308, 0.5, "x", "", [], {}, [1.0],
           {"a": 1}, float("nan"), float("inf")]  # fmt: skip


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for k, v in enumerate(obj):
            yield from _leaves(v, (*path, k))
    yield path


def _at(obj, path):
    for p in path:
        obj = obj[p]
    return obj


def _mutate(data: dict, rng: np.random.Generator) -> dict:
    d = copy.deepcopy(data)
    # profiles are free-form timings: leave them out of the draw (they mean nothing)
    paths = [p for p in _leaves(d) if p and "profile" not in p]
    path = paths[int(rng.integers(len(paths)))]
    parent, key = _at(d, path[:-1]), path[-1]
    kind = int(rng.integers(4))
    if kind == 0 and isinstance(parent, dict):
        del parent[key]
    elif kind == 1 and isinstance(_at(d, path), float):
        parent[key] = _at(d, path) * float(rng.choice([-1.0, 0.5, 2.0])) + float(rng.normal())
    elif kind == 2 and isinstance(parent, list) and len(parent) > 1:
        parent.pop(key)
    else:
        parent[key] = copy.deepcopy(_VALUES[int(rng.integers(len(_VALUES)))])
    return d


def test_fuzz_mutations_refused_naming_the_field_or_meaning_kept(real):
    """400 seeded random mutations: each is refused with a ValueError naming a field, or the
    certificate means what it meant, or differs only in offsets: lowered (sound, a weaker claim),
    or raised no further than the direction's witness allows, or raised in a direction without a
    witness beyond what the falsification sample finds: no audit short of re-verifying can tell
    those from the truth (the limits of a check without a solver; counted, and left to the note
    of issue 20)."""
    base = Certificate.from_dict(real["data"])
    rng = np.random.default_rng(20)
    refused = accepted = undetectable = 0
    for _ in range(400):
        mutated = _mutate(real["data"], rng)
        try:
            cert = Certificate.from_dict(mutated)
            check_policies(cert, real["nets"])
        except ValueError as err:
            msg = str(err)
            assert msg.startswith("certificate: ") and "\n" not in msg, msg
            assert "field" in msg or "pair (" in msg, msg
            refused += 1
            continue
        accepted += 1
        same = _meaning(cert) == _meaning(base)
        if not same:  # only offsets may differ, each no higher than its witness allows
            a, b = _meaning(cert), _meaning(base)
            assert a[:5] == b[:5] and len(a[5]) == len(b[5])
            for (_, em, vs, offs), (_, em0, vs0, offs0), step in zip(
                    a[5], b[5], (s for e in cert.entries for s in e.steps), strict=True):
                assert (em, vs) == (em0, vs0)
                for o, o0, w in zip(offs, offs0, step.witnesses or (None,) * K, strict=True):
                    if o is None or o0 is None or o <= o0:
                        continue
                    assert w is None or o <= w.value  # above a witness: refused on load
                    undetectable += w is None
    assert refused >= 200 and accepted >= 20 and undetectable <= accepted


@pytest.mark.parametrize("field", ["witness", "offset", "seconds"])
def test_huge_integers_are_refused_naming_the_field(real, field):
    """JSON's integers are unbounded: ``10**40`` as a witness's value, an offset or a pair's
    seconds is refused like any bad number (it has no float64 check to pass by accident)."""
    d = copy.deepcopy(real["data"])
    pair = d["pairs"][0]
    if field == "witness":
        pair["steps"][0]["witnesses"][0]["value"] = 10**400
    elif field == "offset":
        pair["steps"][0]["offsets"][0] = 10**400
    else:
        pair["seconds"] = 10**400
    with pytest.raises(ValueError, match="field pairs\\[0\\]"):
        Certificate.from_dict(d)


def _unsafe_empty(data: dict, step: int = 0) -> dict:
    d = copy.deepcopy(data)
    st = d["pairs"][0]["steps"][step]
    st.update(empty=True, offsets=[None] * K, status=["infeasible"] * K, witnesses=None)
    st["verified_safe"] = True
    for later in d["pairs"][0]["steps"][step + 1:]:
        later.update(empty=True, offsets=[None] * K, status=["infeasible"] * K, witnesses=None,
                     verified_safe=True)  # fmt: skip
    d["pairs"][0]["verified_safe"] = d["pairs"][0]["steps"][0]["verified_safe"]
    d["verified_safe"] = d["pairs"][0]["verified_safe"]
    return d


def test_unsound_mutations_are_refused(real, tmp_path):
    """Every unsound edit: an offset raised beyond its witness (a shrunk polygon), a flipped
    ``empty`` (first step, so a claimed ``verified safe``), contradictions of the issue's list."""
    data = real["data"]
    # a shrunk polygon: each offset raised beyond its witness
    for k in range(K):
        w = data["pairs"][0]["steps"][0]["witnesses"][k]
        if w is None:
            continue
        d = copy.deepcopy(data)
        d["pairs"][0]["steps"][0]["offsets"][k] = w["value"] + 1e-3
        with pytest.raises(ValueError, match=rf"offsets\[{k}\].*above its witness"):
            Certificate.from_dict(d)
    # a flipped empty: well formed, claims safety, refused by the sample against the policies
    flipped = Certificate.from_dict(_unsafe_empty(data))
    assert flipped.verified_safe
    with pytest.raises(ValueError, match=r"pair \(0, 1\) step 1 is marked empty"):
        check_policies(flipped, real["nets"])
    # ... and so by the shield's load (the policies from the recorded paths)
    (tmp_path / "flip.json").write_text(json.dumps(_unsafe_empty(data)))
    from shield.certificate import load_policies

    with pytest.raises(ValueError, match="marked empty"):
        load_policies(load_certificate(tmp_path / "flip.json"), relative_to=real["root"])
    contradictions = {
        "empty": lambda d: d["pairs"][0]["steps"][0].update(empty=True, offsets=[None] * K,
                                                             witnesses=None),  # fmt: skip
        "directions": lambda d: d["pairs"][0]["steps"][1]["directions"][0].__setitem__(0, 0.9),
        "options.steps": lambda d: d["options"].update(steps=1),
        "complete": lambda d: d.update(complete=False),
        "options.time_limit": lambda d: d["options"].update(time_limit=float("nan")),
        "policies\\[0\\].path": lambda d: d["policies"][0].update(path=7),
        "missing field policies\\[1\\].path": lambda d: d["policies"][1].pop("path"),
    }
    for field, mutate in contradictions.items():
        d = copy.deepcopy(data)
        mutate(d)
        with pytest.raises(ValueError, match=field):
            Certificate.from_dict(d)


@pytest.mark.parametrize(
    ("content", "reason"),
    [(b"\xff\xfe{}", "not UTF-8"), (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
     (b'{"version": ' + b"9" * 5000 + b"}", "digits"), (b'{"a": NaN}', "NaN"), (b"", "Expecting")],
)  # fmt: skip
def test_bad_json_names_the_file(tmp_path, content, reason):
    path = tmp_path / "c.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=reason) as info:
        load_certificate(path)
    assert str(info.value).startswith(f"{path}: ")


# -- the cache ------------------------------------------------------------------------------------


def test_poisoned_cache_entry_is_recomputed(real, tmp_path):
    """An entry edited to a tiny, 'safe' RBPOA (its key hash still right) is a miss: recomputed,
    and the certificate is the true one; an entry copied from another cache is a miss too."""
    system, nets, paths, D = real["system"], real["nets"], real["paths"], unit_directions(K)
    opts = VerifyOptions(steps=2)
    cache = PairCache(tmp_path / "cache")
    run_verification(system, nets, paths, D, tmp_path / "a.json", cache=cache, options=opts,
                     backend="serial")  # fmt: skip
    key = pair_cache_key(system, nets, 0, 1, D, opts)
    assert oct(os.stat(cache.root / "key").st_mode & 0o777) == "0o600"
    path = cache.path(key)
    entry = json.loads(path.read_text())
    for st in entry["pair"]["steps"]:  # the collision set's own support: verified safe
        st["offsets"] = list(system.collision.support(np.asarray(st["directions"])))
        st.update(witnesses=None, verified_safe=True, status=["optimal"] * K)
    entry["pair"]["verified_safe"] = True
    path.write_text(json.dumps(entry))
    rep = run_verification(system, nets, paths, D, tmp_path / "b.json", cache=cache, options=opts,
                           backend="serial")  # fmt: skip
    assert rep.pairs("computed") == [(0, 1)] and any("MAC" in n for n in rep.notes)
    assert not rep.certificate.verified_safe
    # the recomputed entry is good again; copied into another cache, it is a miss there
    other = PairCache(tmp_path / "other")
    target = other.path(key)
    target.parent.mkdir(parents=True)
    target.write_bytes(path.read_bytes())
    assert cache.get(key, (0, 1)) is not None and other.get(key, (0, 1)) is None


# -- runs on one --out ----------------------------------------------------------------------------


def _cli(real, out, *extra, steps="2"):
    return ["verify", "--scenario", "circle-swap", "--n-agents", "2", "--policies", *real["paths"],
            "--directions", str(K), "--steps", steps, "--out", str(out), "--no-cache",
            "--no-progress", "--backend", "serial", *extra]  # fmt: skip


def test_second_concurrent_run_fails_at_once(real, tmp_path, capsys):
    out = tmp_path / "c.json"
    with _OutLock(out):  # as a first run holds it
        assert main(_cli(real, out)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rebar verify: error: --out: another rebar verify is writing")
    assert "\n" not in err and not out.exists()
    # a killed run's temporary files (atomic_write's ``.<name>.*.tmp``) go with the next run
    stale = [tmp_path / ".c.json.k1ll3d.tmp", tmp_path / ".c.partial.json.k1ll3d.tmp"]
    for f in stale:
        f.write_bytes(b"x" * 1000)
    assert main(_cli(real, out)) == 0 and load_certificate(out).complete  # the lock is gone
    assert not any(f.exists() for f in stale) and not out.with_name("c.json.lock").exists()


def test_out_of_another_run_needs_force_and_is_replaced_by_a_superset(real, tmp_path, capsys):
    out = tmp_path / "c.json"
    out.write_text(real["out"].read_text())
    # another run (one step): refused without --force
    other = _cli(real, out, steps="1")
    assert main(other) == 2
    assert "holds a certificate of another run" in capsys.readouterr().err
    before = out.read_bytes()
    assert main([*other, "--force"]) == 0
    assert json.loads(out.read_text())["options"]["steps"] == 1 and out.read_bytes() != before
    assert not partial_path(out).exists()
    # a policy file as --out, a folder as --out
    assert main(_cli(real, real["paths"][0])) == 2
    assert "is the policy file of agent 0" in capsys.readouterr().err
    assert main(_cli(real, tmp_path)) == 2
    assert "is a folder" in capsys.readouterr().err


def test_resume_refuses_another_verifier_version(real, tmp_path):
    out = tmp_path / "c.json"
    data = json.loads(real["out"].read_text())
    data["options"]["verifier"] = "0" * 64
    for p in data["policies"]:
        p["path"] = os.path.relpath(os.path.join(real["root"], p["path"]), tmp_path)
    out.write_text(json.dumps(data))
    system, nets, paths = real["system"], real["nets"], real["paths"]
    with pytest.raises(ResumeError, match="another version of the verifier"):
        run_verification(system, nets, paths, unit_directions(K), out, resume=True,
                         options=VerifyOptions(steps=2), backend="serial")  # fmt: skip
    with pytest.raises(InputError, match="another run: .*another version of the verifier"):
        run_verification(system, nets, paths, unit_directions(K), out,
                         options=VerifyOptions(steps=2), backend="serial")  # fmt: skip


def test_rerun_over_a_complete_certificate_keeps_it_whole_after_sigint(real, tmp_path):
    """A re-run of the same verification, interrupted (SIGINT) as soon as it holds the lock:
    the complete certificate at --out is still complete (untouched, or replaced by a superset)."""
    out = tmp_path / "c.json"
    data = json.loads(real["out"].read_text())
    for p in data["policies"]:
        p["path"] = os.path.relpath(os.path.join(real["root"], p["path"]), tmp_path)
    out.write_text(json.dumps(data))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "training.cli", *_cli(real, out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    lock = out.with_name(out.name + ".lock")
    for _ in range(600):  # until the run holds the lock (it then has read --out)
        if lock.exists() or proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 130), err
    assert "Traceback" not in err
    cert = load_certificate(out)
    assert cert.complete and cert.pairs == [(0, 1)]
    assert not list(tmp_path.glob(".c.json.*"))  # no temporary file left


def test_workers_die_with_their_parent(tmp_path):
    """SIGKILL the parent of a run whose worker is in a long job: the worker goes too."""
    pid_file = tmp_path / "worker.pid"
    script = f"""
import os, sys, time
sys.path.insert(0, {str(ROOT)!r})
from shield.verify.scheduler import Call, run_pair_jobs
from tests.shield.test_tamper import _sleep_job
def job():
    yield Call(_sleep_job, ({str(pid_file)!r},))
run_pair_jobs([("a", job)], 1, lambda k, v: None, source_hash="", start_here=False)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT)
    for _ in range(1200):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    proc.kill()
    proc.wait()
    for _ in range(200):  # the kernel kills it at once (PR_SET_PDEATHSIG); allow scheduling
        if not _alive(worker):
            break
        time.sleep(0.05)
    assert not _alive(worker)


def _sleep_job(pid_file: str) -> None:
    Path(pid_file).write_text(str(os.getpid()))
    time.sleep(300)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False



# -- bad policy files: one line, exit code 2 -----------------------------------------------------


def _bad_npz(kind: str, good: Path, path: Path) -> None:
    import zipfile

    blob = good.read_bytes()
    if kind == "truncated":
        path.write_bytes(blob[: len(blob) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "bad-crc":
        data = bytearray(blob)
        data[blob.index(b"NUMPY") + 150] ^= 0xFF
        path.write_bytes(bytes(data))
    elif kind == "npy-renamed":
        np.save(path.with_suffix(".npy"), np.zeros(3))
        path.with_suffix(".npy").rename(path)
    elif kind == "huge-header":
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("W0.npy", b"\x93NUMPY\x01\x00" + (60000).to_bytes(2, "little")
                        + b" " * 60000)  # fmt: skip
    else:  # a dtype: complex, string, bool weights
        w = {"complex": np.ones((4, 8)) + 1j, "string": np.full((4, 8), "1"),
             "bool": np.ones((4, 8), bool)}[kind]  # fmt: skip
        np.savez(path, W0=w, b0=np.zeros(4), W1=np.ones((2, 4)), b1=np.zeros(2))


@pytest.mark.parametrize("kind", ["truncated", "empty", "bad-crc", "npy-renamed", "huge-header",
                                  "complex", "string", "bool"])  # fmt: skip
def test_bad_policy_file_is_one_line_exit_2(real, tmp_path, capsys, kind):
    bad = tmp_path / "agent_0.npz"
    _bad_npz(kind, Path(real["paths"][0]), bad)
    rc = main(["verify", "--scenario", "circle-swap", "--n-agents", "2", "--policies", str(bad),
               real["paths"][1], "--directions", str(K), "--out", str(tmp_path / "c.json"),
               "--no-cache", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    assert err.startswith(f"rebar verify: error: {bad}: not a readable .npz policy file (")


def test_forced_run_that_does_not_cover_the_old_pairs_writes_the_partial_file(real, tmp_path):
    """``force`` over another run's certificate, verifying none of its pairs: ``--out`` keeps the
    old certificate and the new one goes to ``<stem>.partial.json``."""
    out = tmp_path / "c.json"
    out.write_text(real["out"].read_text())
    before = out.read_bytes()
    rep = run_verification(real["system"], real["nets"], real["paths"], unit_directions(K), out,
                           pairs=[], options=VerifyOptions(steps=1), force=True,
                           backend="serial")  # fmt: skip
    assert rep.path == partial_path(out) == tmp_path / "c.partial.json"
    assert out.read_bytes() == before and load_certificate(rep.path).pairs == []
    assert any("unchanged" in n for n in rep.notes)
