"""Settings for the whole suite: headless rendering, and no writes outside temporary folders."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SI_POLICIES = SHARED / "reference" / "rebar-policies" / "single_integrator"

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True, scope="session")
def _private_verifier_cache(tmp_path_factory):
    """Point the verifier's pair cache (``rebar verify``) at a temporary folder."""
    old = os.environ.get("REBAR_CACHE_DIR")
    os.environ["REBAR_CACHE_DIR"] = str(tmp_path_factory.mktemp("rebar-cache"))
    yield
    if old is None:
        os.environ.pop("REBAR_CACHE_DIR", None)
    else:
        os.environ["REBAR_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def si_certificate(tmp_path_factory) -> Path:
    """A real, sound, loose certificate of the paper's single-integrator pair (epoch 19) on
    ``rvo-pair-si``: 8 directions, 2 s per MILP, computed once per session by the verifier."""
    import rebar_env
    from shield.certificate import build_certificate, write_certificate
    from shield.network import load_network
    from shield.verify.rebar import verify_pair

    paths = [SI_POLICIES / f"avoid_agent_{a}_19.npz" for a in (1, 2)]
    if not all(p.is_file() for p in paths):
        pytest.skip(f"shared reference policies not found in {SI_POLICIES}")
    system = rebar_env.make_scenario("rvo-pair-si").system
    nets = [load_network(p, input_dim=8) for p in paths]
    directions = rebar_env.unit_directions(8)
    result = verify_pair(system, nets, 0, 1, directions, steps=1, time_limit=2.0)
    out = tmp_path_factory.mktemp("cert") / "cert.json"
    write_certificate(out, build_certificate(system, nets, paths, directions, [result]))
    return out
