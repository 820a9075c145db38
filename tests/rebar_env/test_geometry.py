"""Polygon: containment on boundary cases, construction and validation."""

import numpy as np
import pytest

from rebar_env import Polygon, unit_directions


def test_box_contains_its_boundary_and_nothing_beyond():
    box = Polygon.box(1.0)
    pts = np.array(
        [
            [0.0, 0.0],
            [1.0, 0.0],  # on a facet
            [-1.0, 1.0],  # a corner
            [1.0 + 2.0**-40, 0.0],  # just outside
            [0.0, -1.0 - 2.0**-40],
            [2.0, 2.0],
        ]
    )
    np.testing.assert_array_equal(box.contains(pts), [True, True, True, False, False, False])
    # tolerance widens the set
    assert box.contains([1.0 + 1e-9, 0.0], tol=1e-8)


def test_box_per_axis_and_centre():
    b = Polygon.box([2.0, 0.5], center=(1.0, -1.0))
    np.testing.assert_array_equal(
        b.contains([[3.0, -0.5], [3.0, -0.4], [-1.0, -1.5], [-1.1, -1.0]]),
        [True, False, True, False],
    )
    assert b.area == pytest.approx(4.0 * 1.0)


def test_from_vertices_diamond():
    d = Polygon.from_vertices([[1, 0], [0, 1], [-1, 0], [0, -1], [0, 0]])  # interior point dropped
    assert d.vertices.shape == (4, 2)
    assert d.area == pytest.approx(2.0)
    np.testing.assert_array_equal(
        d.contains([[0.49, 0.49], [0.51, 0.51], [0.0, 0.99], [0.0, 1.01]]),
        [True, False, True, False],
    )
    assert d.contains_polygon(Polygon.box(0.4))
    assert not d.contains_polygon(Polygon.box(0.6))


def test_support_and_directions():
    u = unit_directions(8)
    assert u.shape == (8, 2)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)
    np.testing.assert_allclose(Polygon.box(1.0).support([[1.0, 0.0], [1.0, 1.0]]), [-1.0, -2.0])


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Polygon.box(0.0), "radius"),
        (lambda: Polygon.box(np.inf), "radius"),
        (lambda: Polygon(np.eye(2), [1.0, 1.0]), "H"),
        (lambda: Polygon(np.array([[1.0, 0], [-1, 0], [0, 1]]), [1.0, 1.0, 1.0]), "H, d"),
        (lambda: Polygon(np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]), [1, 1, 1]), "d"),
        (lambda: Polygon(np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]), [1, -2, 1, 1]), "H, d"),
        (lambda: Polygon.from_vertices([[0, 0], [1, 1], [2, 2]]), "vertices"),
        (lambda: unit_directions(2), "directions"),
    ],
)
def test_bad_polygons_name_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_round_trip():
    p = Polygon.from_vertices([[0, 0], [2, 0], [1, 1.5]])
    q = Polygon.from_dict(p.to_dict())
    np.testing.assert_allclose(q.vertices, p.vertices)
    with pytest.raises(ValueError, match="'d'"):
        Polygon.from_dict({"H": p.H.tolist()})
