"""Settings for the whole suite: headless rendering, and no writes outside temporary folders."""

from __future__ import annotations

import os

import pytest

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
