"""``rebar verify`` and ``rebar plot`` end to end on the reference single-integrator pair."""

from __future__ import annotations

import pytest

from shield.certificate import load_certificate
from shield.runtime.online import OnlineChecker
from training.cli import main

from .conftest import REFERENCE


@pytest.mark.slow
def test_verify_then_plot(tmp_path, reference, capsys):
    pols = [str(REFERENCE / "rebar-policies/single_integrator" / f"avoid_agent_{k}_19.npz")
            for k in (1, 2)]  # fmt: skip
    out = tmp_path / "cert.json"
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", *pols, "--directions", "4",
               "--next-state-in-domain", "--time-limit", "0.5", "--out", str(out),
               "--no-progress"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "(0, 1)" in text and "system verified safe: False" in text
    cert = load_certificate(out)
    assert cert.pairs == [(0, 1)] and cert.complete and not cert.verified_safe
    assert cert.options["next_state_in_domain"] is True
    png = tmp_path / "fig.png"
    assert main(["plot", str(out), "--out", str(png), "--samples", "20000"]) == 0
    assert png.stat().st_size > 10_000


def test_verify_rejects_wrong_policy_count(tmp_path, reference, capsys):
    pol = str(REFERENCE / "rebar-policies/single_integrator/avoid_agent_1_19.npz")
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", pol, "--out",
               str(tmp_path / "c.json")])  # fmt: skip
    assert rc == 2
    assert "--policies" in capsys.readouterr().err


def test_verify_method_cells(tmp_path, reference, capsys):
    """``--method cells`` writes a certificate with cell-bound offsets below the MILP's exact
    reference and the best members found above them; the shield loads it like any other."""
    import numpy as np

    pols = [str(REFERENCE / "rebar-policies/single_integrator" / f"avoid_agent_{k}_19.npz")
            for k in (1, 2)]  # fmt: skip
    out = tmp_path / "cert-cells.json"
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", *pols, "--directions", "8",
               "--method", "cells", "--time-limit", "2", "--out", str(out), "--no-progress",
               "--no-cache"])  # fmt: skip
    assert rc == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "(0, 1)" in line)
    assert "cell bound" in row and "optimal" not in row
    cert = load_certificate(out)
    assert cert.options["method"] == "cells"
    assert "cell_bound" in cert.options["margin"]
    step = cert.entries[0].steps[0]
    assert list(step.status) == ["cell_bound"] * 8
    off = np.array(step.offsets, float)
    members = np.array([np.inf if m is None else m for m in step.profile.members_min])
    assert np.all(off <= members)
    checker = OnlineChecker.from_certificate(cert)
    far = checker.check(np.array([2.0, 2.0, 0, 0, 8.0, 8.0, 0, 0]))  # 6 apart: beyond any reach
    near = checker.check(np.array([5.0, 5.0, 0, 0, 5.5, 5.0, 0, 0]))  # inside the collision box
    assert far.certified.tolist() == [[True]] and near.certified.tolist() == [[False]]


def test_verify_method_leaves(tmp_path, reference, capsys):
    """``--method leaves`` (a second a direction here) writes a loadable certificate of
    cell-bound offsets, each below its direction's witness, the options naming the method and
    its leaf seconds."""
    import numpy as np

    pols = [str(REFERENCE / "rebar-policies/single_integrator" / f"avoid_agent_{k}_19.npz")
            for k in (1, 2)]  # fmt: skip
    out = tmp_path / "cert-leaves.json"
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", *pols, "--directions", "4",
               "--method", "leaves", "--time-limit", "1", "--out", str(out), "--no-progress",
               "--no-cache"])  # fmt: skip
    assert rc == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "(0, 1)" in line)
    assert "cell bound" in row
    cert = load_certificate(out)
    assert cert.options["method"] == "leaves" and cert.options["leaf_seconds"] > 0
    step = cert.entries[0].steps[0]
    assert list(step.status) == ["cell_bound"] * 4
    off = np.array(step.offsets, float)
    assert all(w is not None for w in step.witnesses)
    assert np.all(off <= np.array([w.value for w in step.witnesses]))


def test_verify_reports_implied_directions(tmp_path, capsys):
    """Constant policies: most of 16 directions are implied by their neighbours; the table says
    so, and the certificate (validated on load) records them."""
    import numpy as np

    pols = []
    for k, u in enumerate([(0.3, -0.2), (-0.5, 0.1)]):
        path = tmp_path / f"const_{k}.npz"
        np.savez(path, W0=np.zeros((3, 8)), b0=np.ones(3), W1=np.zeros((2, 3)), b1=np.array(u))
        pols.append(str(path))
    out = tmp_path / "cert.json"
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", *pols, "--directions", "16",
               "--out", str(out), "--no-progress", "--no-cache"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    status = list(load_certificate(out).entries[0].steps[0].status)
    n = status.count("implied")
    assert n >= 4 and set(status) == {"optimal", "implied"}
    assert f"directions: {n} of 16 implied" in text
    row = next(line for line in text.splitlines() if "(0, 1)" in line)
    assert f"optimal, {n} implied" in row


def test_verify_reports_stopped_milps(tmp_path, reference, capsys):
    """MILPs stopped by ``--time-limit`` are counted in the status column and under the table,
    with the hint towards ``--method auto``; the certificate records them as ``time_limit``."""
    pols = [str(REFERENCE / "rebar-policies/single_integrator" / f"avoid_agent_{k}_19.npz")
            for k in (1, 2)]  # fmt: skip
    out = tmp_path / "cert.json"
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", *pols, "--directions", "4",
               "--time-limit", "0.001", "--method", "milp", "--out", str(out), "--no-progress",
               "--no-cache"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    status = list(load_certificate(out).entries[0].steps[0].status)
    n = status.count("time_limit")
    assert n >= 1
    row = next(line for line in text.splitlines() if "(0, 1)" in line)
    assert f"{n} stopped" in row
    assert f"directions: {n} of 4 bounded by a MILP stopped at its time limit" in text
    assert "--method auto adds the cell bound" in text


@pytest.mark.parametrize(
    ("args", "flag"),
    [(["--directions", "10000000"], "--directions"), (["--directions", "2"], "--directions"),
     (["--n-agents", "100000"], "--n-agents")],
)  # fmt: skip
def test_verify_limits_before_any_work(tmp_path, capsys, args, flag):
    """The documented maxima (10,000 directions, 256 agents) are checked before a scenario is
    built or a policy read: the policy files here do not even exist."""
    out = tmp_path / "c.json"
    rc = main(["verify", "--scenario", "circle-swap", "--policies", "nope_0.npz", "nope_1.npz",
               *args, "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith(f"rebar verify: error: {flag}:") and "\n" not in err
    assert not out.exists()
