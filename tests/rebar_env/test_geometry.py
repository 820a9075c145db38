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


# -- the half-plane sweep against pairwise vertex enumeration (issue 20) ------------------------


def _reference_vertices(H, d):
    """Every pairwise line intersection that satisfies all rows, hulled: O(m^3), the reference."""
    from rebar_env.geometry import _convex_hull

    m = H.shape[0]
    i, j = np.triu_indices(m, k=1)
    det = H[i, 0] * H[j, 1] - H[i, 1] * H[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    pts = np.stack([(d[i] * H[j, 1] - H[i, 1] * d[j]) / det,
                    (H[i, 0] * d[j] - d[i] * H[j, 0]) / det], axis=1)  # fmt: skip
    pts = pts[np.all(pts @ H.T <= d + 1e-9 * max(1.0, float(np.max(np.abs(d)))), axis=1)]
    normals = H / np.linalg.norm(H, axis=1, keepdims=True)
    angles = np.sort(np.arctan2(normals[:, 1], normals[:, 0]))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    if pts.shape[0] < 3 or np.max(gaps) >= np.pi - 1e-12:
        return None
    hull = _convex_hull(pts)
    return hull if hull.shape[0] >= 3 and _area(hull) > 1e-12 else None


def _area(v):
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _random_case(rng, kind):
    m = int(rng.integers(3, 40))
    if kind == "random":
        return rng.normal(size=(m, 2)), rng.uniform(-0.5, 2, size=m)
    if kind == "redundant":  # the support of a hull, a third of the rows loosened
        pts, D = rng.normal(size=(8, 2)), rng.normal(size=(m, 2))
        d = -np.min(D @ pts.T, axis=1)
        d[: m // 3] += rng.uniform(0, 1, m // 3)
        return -D, d
    if kind == "parallel":  # every row twice, rescaled, other offsets
        H = rng.normal(size=(m, 2))
        return np.concatenate([H, H * rng.uniform(0.5, 2)]), rng.uniform(0, 1, 2 * m)
    if kind == "unbounded":  # normals within a half circle
        a = rng.uniform(0, 0.99 * np.pi, m)
        return np.stack([np.cos(a), np.sin(a)], axis=1), rng.uniform(0, 1, m)
    if kind == "directions":  # evenly spaced directions, as the verifier's, often empty
        a = 2 * np.pi * np.arange(m) / m
        return np.stack([np.cos(a), np.sin(a)], axis=1), rng.uniform(-0.2, 1, m)
    return rng.normal(size=(m, 2)), rng.uniform(-2, 0.3, m)  # "empty": mostly empty


@pytest.mark.parametrize("kind", ["random", "redundant", "parallel", "unbounded", "directions",
                                  "empty"])  # fmt: skip
def test_sweep_matches_pairwise_enumeration(kind):
    rng = np.random.default_rng(20)
    seen = 0
    for _ in range(300):
        H, d = _random_case(rng, kind)
        ref = _reference_vertices(H, d)
        try:
            poly = Polygon(H, d)
        except ValueError:
            assert ref is None
            continue
        assert ref is not None
        seen += 1
        assert poly.area == pytest.approx(_area(ref), rel=1e-9, abs=1e-12)
        # the same set: each vertex list lies in the other polygon; the sweep may keep a
        # near-collinear extra vertex (within 1e-9), never lose one
        assert np.all(Polygon(H, d).contains(ref, tol=1e-7))
        assert np.all(ref @ H.T <= d + 1e-7) and np.all(poly.vertices @ H.T <= d + 1e-7)
        for v in ref:
            assert np.min(np.linalg.norm(poly.vertices - v, axis=1)) <= 1e-7
    assert (seen > 0) == (kind not in ("unbounded", "empty"))


def test_sweep_is_linear_in_memory():
    """3,000 facets, each one a vertex: no m^2 arrays (the pairwise enumeration took ~50 m^2
    bytes, 450 MB here)."""
    import tracemalloc

    D = unit_directions(3_000)
    tracemalloc.start()
    poly = Polygon(D, 1.0 + D @ np.array([0.3, -1.0]))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(poly.vertices) == 3_000
    assert poly.area == pytest.approx(np.pi, rel=1e-5)
    assert peak < 20e6
