"""MultiAgentSystem: dynamics against hand-computed steps, limits, validation, serialisation."""

import numpy as np
import pytest

from rebar_env import MultiAgentSystem, Polygon, double_integrator, single_integrator


def _system(dyn, **kw):
    args = dict(u_max=1.0, position_low=0.0, position_high=10.0, velocity_max=1.0)
    args.update(kw)
    return MultiAgentSystem.homogeneous(2, dyn, **args)


def test_single_integrator_step_by_hand():
    sys_ = _system(single_integrator())
    x = np.array([[1.0, 2.0, 0.3, 0.4], [5.0, 6.0, -1.0, 0.0]])
    u = np.array([[0.5, -0.25], [-1.0, 1.0]])
    # p' = p + u, v' = u
    expected = np.array([[1.5, 1.75, 0.5, -0.25], [4.0, 7.0, -1.0, 1.0]])
    np.testing.assert_array_equal(sys_.step(x, u), expected)


@pytest.mark.parametrize(
    "dt, expected",
    [
        # p' = p + dt v + dt^2/2 u, v' = v + dt u with x = (1, 2, .5, -.5), u = (1, 2)
        (1.0, [2.0, 2.5, 1.5, 1.5]),
        (0.5, [1.375, 2.0, 1.0, 0.5]),
    ],
)
def test_double_integrator_step_by_hand(dt, expected):
    sys_ = _system(double_integrator(dt), u_max=2.0)
    x = np.array([[1.0, 2.0, 0.5, -0.5], [0.0, 0.0, 0.0, 0.0]])
    u = np.array([[1.0, 2.0], [0.0, 0.0]])
    nxt = sys_.step(x, u)
    np.testing.assert_allclose(nxt[0], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(nxt[1], np.zeros(4))


def test_controls_are_clipped_before_the_step():
    sys_ = _system(single_integrator(), u_max=[1.0, 0.5])
    x = np.zeros((2, 4))
    u = np.array([[3.0, -3.0], [-0.2, 0.1]])
    np.testing.assert_array_equal(sys_.step(x, u)[:, :2], [[1.0, -0.5], [-0.2, 0.1]])


def test_exogenous_term_and_batched_shapes():
    dyn = single_integrator()
    sys_ = MultiAgentSystem(
        A=np.repeat(dyn.A[None], 3, 0),
        B=np.repeat(dyn.B[None], 3, 0),
        c=np.array([[0.1, 0.0, 0.0, 0.0]] * 3),
        u_low=-np.ones((3, 2)),
        u_high=np.ones((3, 2)),
        x_low=-10 * np.ones((3, 4)),
        x_high=10 * np.ones((3, 4)),
        eps=np.zeros((3, 4)),
        collision=Polygon.box(1.0),
    )
    x = np.zeros((5, 7, 3, 4))
    out = sys_.step(x, np.zeros((5, 7, 3, 2)))
    assert out.shape == (5, 7, 3, 4)
    np.testing.assert_array_equal(out[..., 0], 0.1)
    assert sys_.in_collision(x).shape == (5, 7, 3)
    assert sys_.pairs == [(0, 1), (0, 2), (1, 2)]


def test_in_domain_and_measure_bounds():
    sys_ = _system(single_integrator(), eps=[0.5, 0.5, 0.1, 0.1])
    x = np.array([[0.0, 10.0, 1.0, -1.0], [10.5, 5.0, 0.0, 0.0]])
    np.testing.assert_array_equal(sys_.in_domain(x), [True, False])
    rng = np.random.default_rng(0)
    for _ in range(50):
        y = sys_.measure(x, rng)
        assert np.all(y >= sys_.x_low) and np.all(y <= sys_.x_high)
        inside = sys_.in_domain(x)
        assert np.all(np.abs(y[inside] - x[inside]) <= sys_.eps[inside] + 1e-12)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"u_max": -1.0}, "u_max"),
        ({"velocity_max": [1.0, 2.0, 3.0]}, "velocity_max"),
        ({"position_low": 5.0, "position_high": 1.0}, "x_low/x_high"),
        ({"eps": [-0.1, 0, 0, 0]}, "eps"),
        ({"eps": [np.nan, 0, 0, 0]}, "eps"),
        ({"measurement": "telepathic"}, "measurement"),
    ],
)
def test_bad_inputs_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        _system(single_integrator(), **kwargs)


def test_bad_construction_arguments():
    with pytest.raises(ValueError, match="n_agents"):
        MultiAgentSystem.homogeneous(
            1, single_integrator(), u_max=1, position_low=0, position_high=1, velocity_max=1
        )
    with pytest.raises(ValueError, match="dt"):
        double_integrator(0.0)
    with pytest.raises(ValueError, match="A"):
        MultiAgentSystem(
            A=np.zeros((4, 4)),
            B=0,
            c=0,
            u_low=0,
            u_high=0,
            x_low=0,
            x_high=0,
            eps=0,
            collision=Polygon.box(1.0),
        )
    good = _system(single_integrator())
    with pytest.raises(ValueError, match="collision"):
        MultiAgentSystem(**{**_fields(good), "collision": 1.0})
    with pytest.raises(ValueError, match="B"):
        MultiAgentSystem(**{**_fields(good), "B": np.zeros((2, 4, 3))})


def _fields(s):
    names = ("A", "B", "c", "u_low", "u_high", "x_low", "x_high", "eps", "collision")
    return {k: getattr(s, k) for k in names}


def test_round_trip_and_hash():
    s = _system(double_integrator(0.5), measurement="independent")
    s2 = MultiAgentSystem.from_dict(s.to_dict())
    assert s2 == s and s2.content_hash() == s.content_hash()
    assert s2.measurement == "independent"
    other = _system(double_integrator(0.5))
    assert other != s
    with pytest.raises(ValueError, match="eps"):
        MultiAgentSystem.from_dict({k: v for k, v in s.to_dict().items() if k != "eps"})
