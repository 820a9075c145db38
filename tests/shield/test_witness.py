"""Witnesses in certificates: every direction's best true member, checked with the real policies
when the policies meet the certificate; a forged one is refused."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import rebar_env
from shield.certificate import Certificate, load_certificate, load_policies
from shield.runtime.wrapper import ShieldWrapper

from .conftest import reference_case, reference_result


def test_reference_witnesses_are_members_close_to_the_exact_minima(reference):
    """On the double-integrator reference pair every direction has a witness, each a member,
    each at most 1e-4 above the published exact minimum and not below it: the offsets are within
    that of the exact values, seen without trusting the solver."""
    system, nets, D, ref_min = reference_case(reference, "double_integrator_epoch15")
    step = reference_result(reference, "double_integrator_epoch15").steps[0]
    values = np.array([w.value for w in step.witnesses])
    assert np.all(values >= ref_min - 1e-9)  # a member cannot beat the exact minimum
    assert np.all(values <= ref_min + 1e-4)
    gaps = np.array(step.entry().gaps())
    assert np.all(gaps >= 0) and np.all(gaps <= 2e-4)


def test_forged_witnesses_and_offsets_are_refused(si_certificate, tmp_path):
    cert = load_certificate(si_certificate)
    step = cert.entries[0].steps[0]
    assert step.witnesses is not None and any(w is not None for w in step.witnesses)
    load_policies(cert)  # the real certificate passes its own audit
    k = next(k for k, w in enumerate(step.witnesses) if w is not None)
    data = json.loads(si_certificate.read_text())
    # an offset raised above its witness's value: a contradiction, refused on load
    raised = copy.deepcopy(data)
    w = raised["pairs"][0]["steps"][0]["witnesses"][k]
    raised["pairs"][0]["steps"][0]["offsets"][k] = w["value"] + 0.5
    with pytest.raises(ValueError, match="above its witness"):
        Certificate.from_dict(raised)
    # a witness moved far from the set (agents 8 apart: no step brings them together): it
    # loads, but the policies refuse it
    moved = copy.deepcopy(data)
    w = moved["pairs"][0]["steps"][0]["witnesses"][k]
    w["state"] = [[1.0, 1.0, 0.0, 0.0], [9.0, 9.0, 0.0, 0.0]]
    w["measurements"] = [w["state"]]
    w["value"] = 1e9  # keeps the offset below it
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(moved))
    forged = load_certificate(path)  # well-formed: only the policies can tell
    with pytest.raises(ValueError, match=f"pair \\(0, 1\\) step 1 direction {k}.*not a member"):
        load_policies(forged)
    with pytest.raises(ValueError, match="not a member"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), forged, mode="shield")
    # a witness whose measurement is further than eps from its state is no member either
    noisy = copy.deepcopy(data)
    w = noisy["pairs"][0]["steps"][0]["witnesses"][k]
    w["measurements"][0][1][0] = w["state"][1][0] + 0.6  # eps is 0.5
    with pytest.raises(ValueError, match="not a member"):
        load_policies(Certificate.from_dict(noisy, source=si_certificate))
