"""Regression: RBPOA polygons whose facets meet in one vertex keep every vertex.

The verdict ``verified_safe`` is a vertex test (``Polygon.contains_polygon``), so a lost vertex
would make an RBPOA look smaller than it is: an unsound "safe".
"""

from __future__ import annotations

import numpy as np
import pytest

from rebar_env.geometry import Polygon, unit_directions
from shield.certificate import polygon_from_offsets, step_verified_safe


@pytest.mark.parametrize("n", [8, 12, 40])
@pytest.mark.parametrize("radius", [0.8, 1.0, 3.3])
def test_support_polygon_of_a_box_is_the_box(n, radius):
    D = unit_directions(n)
    poly = polygon_from_offsets(D, list(Polygon.box(radius).support(D)))
    assert poly is not None
    assert poly.area == pytest.approx((2 * radius) ** 2, rel=1e-9)
    assert len(poly.vertices) == 4


def test_slightly_too_big_set_is_not_safe():
    D = unit_directions(12)
    box = Polygon.box(1.0)
    assert not step_verified_safe(box, D, list(Polygon.box(1.0 + 1e-6).support(D)), False)
    assert step_verified_safe(box, D, list(Polygon.box(1.0).support(D)), False)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(50, 2))
    hull = Polygon.from_vertices(pts)
    poly = polygon_from_offsets(D, list(hull.support(D)))
    assert np.all(poly.contains(hull.vertices, tol=1e-9))
