"""``rebar verify`` and ``rebar plot`` end to end on the reference single-integrator pair."""

from __future__ import annotations

import pytest

from shield.certificate import load_certificate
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
    assert cert.data["options"]["next_state_in_domain"] is True
    png = tmp_path / "fig.png"
    assert main(["plot", str(out), "--out", str(png), "--samples", "20000"]) == 0
    assert png.stat().st_size > 10_000


def test_verify_rejects_wrong_policy_count(tmp_path, reference, capsys):
    pol = str(REFERENCE / "rebar-policies/single_integrator/avoid_agent_1_19.npz")
    rc = main(["verify", "--scenario", "rvo-pair-si", "--policies", pol, "--out",
               str(tmp_path / "c.json")])  # fmt: skip
    assert rc == 2
    assert "--policies" in capsys.readouterr().err
