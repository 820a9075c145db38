"""Scenarios: every name builds, overrides apply, bad names and overrides raise ValueError."""

import numpy as np
import pytest

from rebar_env import SCENARIOS, Polygon, make_scenario


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_builds_with_valid_starts(name):
    sc = make_scenario(name)
    assert sc.name.startswith(name.split("-")[0])
    n = sc.n_agents
    assert sc.goals.shape == (n, 2) and sc.start_positions.shape == (n, 2)
    x0 = sc.sample_initial_states(np.random.default_rng(0), batch=16)
    assert x0.shape == (16, n, 4)
    assert np.all(sc.system.in_domain(x0))
    assert np.all(np.abs(x0[..., :2] - sc.start_positions) <= sc.start_jitter + 1e-12)
    np.testing.assert_array_equal(x0[..., 2:], 0.0)
    for i in sc.static_agents:
        np.testing.assert_array_equal(x0[:, i, :2], np.broadcast_to(sc.start_positions[i], (16, 2)))


def test_overrides_apply():
    sc = make_scenario(
        "circle-swap", n_agents=7, eps=0.0, measurement="independent", collision=Polygon.box(0.3)
    )
    assert sc.n_agents == 7
    assert sc.system.measurement == "independent"
    np.testing.assert_array_equal(sc.system.eps, 0.0)
    assert sc.system.collision.area == pytest.approx(0.36)
    assert make_scenario("rvo-pair-si", max_steps=5).max_steps == 5
    assert make_scenario("rvo-pair-di", dt=0.5).system.B[0, 2, 0] == 0.5


@pytest.mark.parametrize(
    "name, kwargs, field",
    [
        ("nope", {}, "scenario"),
        ("rvo-pair-si", {"n_agents": 3}, "n_agents"),
        ("rvo-pair-si", {"flavour": 1}, "override"),
        ("circle-swap", {"n_agents": 1}, "n_agents"),
        ("rvo-pair-si", {"max_steps": 0}, "max_steps"),
        ("rvo-pair-si", {"goal_radius": -1.0}, "goal_radius"),
        ("rvo-pair-si", {"start_jitter": np.nan}, "start_jitter"),
    ],
)
def test_bad_scenarios_name_the_field(name, kwargs, field):
    with pytest.raises(ValueError, match=field):
        make_scenario(name, **kwargs)
