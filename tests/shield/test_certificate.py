"""Certificates: write atomically, load, validate with errors naming the field, policy hashes."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from rebar_env.geometry import Polygon, unit_directions
from rebar_env.scenarios import make_scenario
from shield.certificate import (
    Certificate,
    build_certificate,
    check_policies,
    load_certificate,
    step_verified_safe,
    write_certificate,
)
from shield.verify.results import PairResult, StepResult

from .test_encoding import _random_nets


def _pair(system, radius: float, steps: int = 1) -> PairResult:
    D = unit_directions(12)
    offs = list(Polygon.box(radius).support(D))
    st = [
        StepResult(D, offs, False, ["optimal"] * 12,
                   step_verified_safe(system.collision, D, offs, False))
        for _ in range(steps)
    ]  # fmt: skip
    return PairResult((0, 1), st, 1.5, st[0].verified_safe)


@pytest.fixture
def setup():
    system = make_scenario("rvo-pair-si").system
    nets = _random_nets(np.random.default_rng(0), system.joint_state_dim)
    return system, nets


def test_roundtrip_and_verdicts(tmp_path, setup):
    system, nets = setup
    for radius, safe in ((0.8, True), (1.4, False)):
        data = build_certificate(system, nets, ["a.npz", "b.npz"], unit_directions(12),
                                 [_pair(system, radius, steps=2)], steps=2)
        path = write_certificate(tmp_path / "cert.json", data)
        cert = load_certificate(path)
        assert cert.system == system
        assert cert.pairs == [(0, 1)]
        assert cert.verified_safe is safe and cert.complete
        poly = cert.pair(0, 1).polygons[0]
        assert isinstance(poly, Polygon) and poly.area == pytest.approx((2 * radius) ** 2)
        check_policies(cert, nets)
    assert not list(tmp_path.glob(".cert.json.*"))  # no temp file left behind


def test_partial_certificate_is_not_safe(tmp_path, setup):
    system = make_scenario("vector-field-10").system
    nets = _random_nets(np.random.default_rng(0), system.joint_state_dim, n=10)
    data = build_certificate(system, nets, [None] * 10, unit_directions(12), [_pair(system, 0.8)])
    assert data.to_dict()["complete"] is False and data.to_dict()["verified_safe"] is False
    cert = load_certificate(write_certificate(tmp_path / "c.json", data))
    assert cert.pairs == [(0, 1)] and not cert.complete and not cert.verified_safe


def test_check_policies_refuses_other_weights(setup):
    system, nets = setup
    cert_data = build_certificate(system, nets, [None, None], unit_directions(12),
                                  [_pair(system, 0.8)])
    cert = Certificate.from_dict(cert_data.to_dict())
    other = _random_nets(np.random.default_rng(1), system.joint_state_dim)
    with pytest.raises(ValueError, match="agent 0"):
        check_policies(cert, other)
    with pytest.raises(ValueError, match="2 agents"):
        check_policies(cert, nets[:1])


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.pop("format"), "format"),
        (lambda d: d.update(version=2), "version"),
        (lambda d: d["system"].pop("A"), "system"),
        (lambda d: d.update(system_hash="0" * 64), "system_hash"),
        (lambda d: d["policies"].pop(), "policies"),
        (lambda d: d["pairs"][0]["steps"][0]["offsets"].pop(), "offsets"),
        (lambda d: d["pairs"][0]["steps"][0]["offsets"].__setitem__(0, "x"), "offsets\\[0\\]"),
        (lambda d: d["pairs"][0]["steps"][0]["status"].__setitem__(0, "maybe"), "status"),
        (lambda d: d["pairs"][0]["steps"][0].update(verified_safe=False), "verified_safe"),
        (lambda d: d["pairs"][0].update(agents=[1, 1]), "agents"),
        (lambda d: d["pairs"][0]["steps"][0].update(directions=[[1.0]]), "directions"),
        (lambda d: d.update(verified_safe=True, pairs=[]), "verified_safe"),
    ],
)
def test_validation_names_the_field(tmp_path, setup, mutate, field):
    system, nets = setup
    good = build_certificate(system, nets, [None, None], unit_directions(12), [_pair(system, 0.8)])
    bad = copy.deepcopy(good.to_dict())
    mutate(bad)
    with pytest.raises(ValueError, match=field):
        Certificate.from_dict(bad)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=field):
        load_certificate(path)
    Certificate.from_dict(good.to_dict())  # the unmutated form is valid


def test_not_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not a JSON"):
        load_certificate(p)
    with pytest.raises(FileNotFoundError):
        load_certificate(tmp_path / "missing.json")


def test_policy_paths_are_relative_to_the_certificate_folder(tmp_path, setup, monkeypatch):
    """The one path rule: a relative policy path is written relative to the certificate's folder
    and resolved against it, so a folder of certificate and policies can be moved whole."""
    import shutil

    from shield.certificate import load_policies
    from shield.network import save_network

    system, nets = setup
    work = tmp_path / "work"
    (work / "pol").mkdir(parents=True)
    for a, net in enumerate(nets):
        save_network(net, work / "pol" / f"agent_{a}.npz")
    monkeypatch.chdir(work)  # the paths below are relative to the working directory
    cert = build_certificate(system, nets, ["pol/agent_0.npz", "pol/agent_1.npz"],
                             unit_directions(12), [_pair(system, 0.8)])  # fmt: skip
    out = write_certificate(work / "certs" / "c.json", cert)
    on_disk = json.loads(out.read_text())
    assert [p["path"] for p in on_disk["policies"]] == ["../pol/agent_0.npz", "../pol/agent_1.npz"]
    moved = shutil.move(str(work), str(tmp_path / "elsewhere"))
    monkeypatch.chdir(tmp_path)
    loaded = load_certificate(f"{moved}/certs/c.json")
    got = load_policies(loaded)
    assert [n.sha256() for n in got] == [n.sha256() for n in nets]
    with pytest.raises(FileNotFoundError, match="agent 0"):
        load_policies(loaded, relative_to=tmp_path)  # another anchor: the files are not there
    # an absolute path stays absolute
    absolute = build_certificate(system, nets, [f"{moved}/pol/agent_0.npz", None],
                                 unit_directions(12), [_pair(system, 0.8)])  # fmt: skip
    data = json.loads(write_certificate(tmp_path / "a.json", absolute).read_text())
    assert data["policies"][0]["path"] == f"{moved}/pol/agent_0.npz"
    assert data["policies"][1]["path"] is None
    with pytest.raises(ValueError, match="agent 1 has no recorded path"):
        load_policies(load_certificate(tmp_path / "a.json"))


def test_require_system_names_what_differs(setup):
    from shield.certificate import require_system
    from shield.errors import InputError

    system, nets = setup
    cert = build_certificate(system, nets, [None, None], unit_directions(12), [_pair(system, 0.8)])
    require_system(cert, system)  # the same system: nothing to say
    other = make_scenario("rvo-pair-di").system
    with pytest.raises(InputError, match="different system.*scenario 'x'") as err:
        require_system(cert, other, "scenario 'x'")
    assert err.value.field == "certificate"
    independent = make_scenario("rvo-pair-si", measurement="independent").system
    with pytest.raises(InputError, match="measurement model"):
        require_system(cert, independent)


def test_profile_roundtrip_and_bad_counts():
    """A step's profile survives its JSON form, the slice count included; a bad count names its
    field (a profile proves nothing, but a certificate on disk is untrusted input)."""
    from shield.certificate.entries import StepProfile

    prof = StepProfile(binaries=46, nodes=(3, 0, 12), seconds_milp=(0.5, 0.0, 1.25), processes=2,
                       sublevel=2)  # fmt: skip
    assert StepProfile.from_dict(json.loads(json.dumps(prof.to_dict()))) == prof
    assert StepProfile.from_dict({"binaries": 3}).sublevel == 0  # older certificates: not recorded
    with pytest.raises(ValueError, match=r"profile\.sublevel"):
        StepProfile.from_dict({"sublevel": "two"})
