"""Convex polygons in the plane, as half-planes ``H p <= d``.

The collision set of a pair of agents, the RBPOAs the verifier computes and the uncertainty boxes
of the online check are all 2-D convex polygons. This module holds the one representation they
share, with vertex enumeration in O(m log m) (a sweep over the half-planes sorted by angle),
area and containment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Polygon", "unit_directions"]


def unit_directions(n: int) -> NDArray[np.float64]:
    """``n`` unit vectors evenly spaced over the circle, the first one ``(1, 0)``.

    :param n: number of directions (at least 3, so that their half-planes can bound a set).
    :return: array of shape ``(n, 2)``.
    """
    if int(n) != n or n < 3:
        raise ValueError(f"directions: need a whole number of at least 3, got {n!r}")
    angles = 2.0 * np.pi * np.arange(int(n)) / int(n)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _as_matrix(name: str, value: ArrayLike, cols: int | None = None) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or (cols is not None and arr.shape[1] != cols):
        want = f"(m, {cols})" if cols is not None else "2-D"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


@dataclass(frozen=True, eq=False)
class Polygon:
    """The convex set ``{p in R^2 : H p <= d}``.

    :param H: facet normals, shape ``(m, 2)``; rows need not be unit length.
    :param d: facet offsets, shape ``(m,)``.

    The set must be bounded and have a non-empty interior; the constructor checks both and raises
    ``ValueError`` otherwise (naming ``H``/``d``), so a ``Polygon`` always has vertices and area.
    """

    H: NDArray[np.float64]
    d: NDArray[np.float64]

    def __post_init__(self) -> None:
        H = _as_matrix("H", self.H, 2)
        d = np.asarray(self.d, dtype=np.float64).reshape(-1)
        if d.shape[0] != H.shape[0]:
            raise ValueError(f"d: expected {H.shape[0]} offsets to match H, got {d.shape[0]}")
        if not np.all(np.isfinite(d)):
            raise ValueError("d: contains NaN or infinite values")
        if H.shape[0] < 3:
            raise ValueError(f"H: a bounded polygon needs at least 3 facets, got {H.shape[0]}")
        if np.any(np.linalg.norm(H, axis=1) == 0.0):
            raise ValueError("H: a facet normal is zero")
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "d", d)
        verts = _halfplane_vertices(H, d)
        if verts.shape[0] < 3 or _shoelace(verts) <= 1e-12:
            raise ValueError("H, d: the polygon is empty, degenerate or unbounded")
        object.__setattr__(self, "_vertices", verts)

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def box(cls, radius: float | ArrayLike, center: ArrayLike = (0.0, 0.0)) -> Polygon:
        """The L-inf ball ``|p - center|_inf <= radius`` (``radius`` may be per axis)."""
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (2,)).copy()
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"radius: must be positive and finite, got {radius!r}")
        c = np.asarray(center, dtype=np.float64).reshape(2)
        H = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        d = np.array([c[0] + r[0], -c[0] + r[0], c[1] + r[1], -c[1] + r[1]])
        return cls(H, d)

    @classmethod
    def from_vertices(cls, vertices: ArrayLike) -> Polygon:
        """The convex hull of ``vertices`` (shape ``(k, 2)``, ``k >= 3``)."""
        pts = _as_matrix("vertices", vertices, 2)
        hull = _convex_hull(pts)
        if hull.shape[0] < 3:
            raise ValueError("vertices: the points are collinear, the polygon would be empty")
        nxt = np.roll(hull, -1, axis=0)
        edge = nxt - hull
        normals = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # outward for a CCW hull
        norms = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / norms
        return cls(normals, np.einsum("ij,ij->i", normals, hull))

    @classmethod
    def from_dict(cls, data: dict) -> Polygon:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(np.asarray(data["H"], dtype=float), np.asarray(data["d"], dtype=float))
        except KeyError as err:
            raise ValueError(f"polygon: missing field {err.args[0]!r}") from None

    # -- queries ------------------------------------------------------------------------------
    @property
    def vertices(self) -> NDArray[np.float64]:
        """Vertices in counter-clockwise order, shape ``(k, 2)``."""
        return self._vertices  # type: ignore[attr-defined]

    @property
    def area(self) -> float:
        """Area of the polygon."""
        return _shoelace(self.vertices)

    def contains(self, points: ArrayLike, tol: float = 0.0) -> NDArray[np.bool_]:
        """Whether each point (shape ``(..., 2)``) satisfies ``H p <= d + tol``."""
        p = np.asarray(points, dtype=np.float64)
        return np.all(p @ self.H.T <= self.d + tol, axis=-1)

    def contains_polygon(self, other: Polygon, tol: float = 1e-9) -> bool:
        """Exact containment ``other ⊆ self``: every vertex of ``other`` lies in ``self``."""
        return bool(np.all(self.contains(other.vertices, tol=tol)))

    def support(self, directions: ArrayLike) -> NDArray[np.float64]:
        """``min_{p in self} c . p`` for each direction ``c`` (rows of ``directions``)."""
        c = np.asarray(directions, dtype=np.float64)
        return np.min(c @ self.vertices.T, axis=-1)

    def to_dict(self) -> dict:
        """JSON-ready ``{"H": [[...]], "d": [...]}``."""
        return {"H": self.H.tolist(), "d": self.d.tolist()}

    def __repr__(self) -> str:
        return f"Polygon(facets={self.H.shape[0]}, area={self.area:.4g})"


def _shoelace(v: NDArray[np.float64]) -> float:
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _convex_hull(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Andrew's monotone chain; counter-clockwise, no repeated or collinear points."""
    pts = np.unique(points, axis=0)
    if pts.shape[0] < 3:
        return pts

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def not_left(o, a, b) -> bool:
        # collinear or clockwise, relative to the lengths (an absolute threshold would drop a
        # true vertex whenever two points are very close)
        scale = np.hypot(a[0] - o[0], a[1] - o[1]) * np.hypot(b[0] - o[0], b[1] - o[1])
        return cross(o, a, b) <= 1e-12 * scale

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and not_left(lower[-2], lower[-1], p):
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in pts[::-1]:
        while len(upper) >= 2 and not_left(upper[-2], upper[-1], p):
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _halfplane_vertices(H: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
    """Vertices of ``{H p <= d}``: sort the half-planes by angle, then one sweep with a deque
    (the classic half-plane intersection), ``O(m log m)`` time and ``O(m)`` memory.

    Returns an empty array when the set is empty or unbounded.

    A half-plane is dropped only when a vertex of the others lies outside it by more than a
    tolerance (``1e-9`` of the scale of the data), so rounding can only keep a near-redundant
    line, which adds a vertex within that tolerance of the true polygon; it never drops a true
    vertex (``contains_polygon`` tests the vertices, so a lost vertex would be unsound).
    """
    norms = np.linalg.norm(H, axis=1)
    n = H / norms[:, None]
    e = d / norms
    # Unbounded check: some direction with H c <= 0 for all rows means a recession direction.
    angles = np.arctan2(n[:, 1], n[:, 0])
    order = np.argsort(angles, kind="stable")
    ang = angles[order]
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    if np.max(gaps) >= np.pi - 1e-12:
        return np.zeros((0, 2))
    n, e = n[order], e[order]
    # Of (near-)parallel rows keep the tightest (a parallel pair has no vertex of its own).
    start = np.concatenate([[True], np.diff(ang) > 1e-12])
    group = np.cumsum(start) - 1
    if group[-1] > 0 and ang[-1] - ang[0] >= 2 * np.pi - 1e-12:
        group[group == group[-1]] = 0  # the last group wraps around to the first (at -pi/pi)
    pick = np.lexsort((e, group))  # by group, then by offset: the first of each is the tightest
    firsts = pick[np.concatenate([[True], np.diff(group[pick]) > 0])]
    firsts = firsts[np.argsort(group[firsts])]
    n, e = n[firsts], e[firsts]
    m = len(e)
    if m < 3:
        return np.zeros((0, 2))
    tol = 1e-9 * max(1.0, float(np.max(np.abs(e))))
    nx, ny = n[:, 0].tolist(), n[:, 1].tolist()
    ee = e.tolist()

    def meet(a: int, b: int) -> tuple[float, float] | None:
        det = nx[a] * ny[b] - ny[a] * nx[b]
        if det <= 1e-12:  # parallel, or an angle of pi or more: no vertex between them
            return None
        return ((ee[a] * ny[b] - ny[a] * ee[b]) / det, (nx[a] * ee[b] - ee[a] * nx[b]) / det)

    def outside(k: int, p: tuple[float, float] | None) -> bool:
        return p is None or nx[k] * p[0] + ny[k] * p[1] > ee[k] + tol

    dq: list[int] = [0] * m
    pts: list[tuple[float, float] | None] = [None] * m  # pts[t]: meet(dq[t], dq[t + 1])
    lo, hi = 0, -1
    for k in range(m):
        while hi - lo >= 1 and outside(k, pts[hi - 1]):
            hi -= 1
        while hi - lo >= 1 and outside(k, pts[lo]):
            lo += 1
        hi += 1
        dq[hi] = k
        if hi > lo:
            pts[hi - 1] = meet(dq[hi - 1], k)
            if pts[hi - 1] is None:  # the new line turns by pi or more: the set is empty
                return np.zeros((0, 2))
    while hi - lo >= 2 and outside(dq[lo], pts[hi - 1]):
        hi -= 1
    while hi - lo >= 2 and outside(dq[hi], pts[lo]):
        lo += 1
    if hi - lo < 2:
        return np.zeros((0, 2))
    last = meet(dq[hi], dq[lo])
    if last is None:
        return np.zeros((0, 2))
    verts = np.array([p for p in pts[lo:hi]] + [last], dtype=np.float64)
    # The sweep tests each vertex only against the lines it meets on its way; check the result
    # against every line in O(m log m): the kept lines, in angle order, must bound a convex
    # cycle (every edge of non-negative length), and then the vertex farthest along a normal n_k
    # is the one between the two kept edges whose angles bracket n_k's, which must satisfy row k.
    kept = np.array(dq[lo : hi + 1])
    ka = np.arctan2(n[kept, 1], n[kept, 0])
    ka[0] -= 2 * np.pi if ka[0] > ka[-1] else 0.0  # a wrapped first group (angle near +pi)
    tangent = np.stack([-n[kept, 1], n[kept, 0]], axis=1)
    if np.any(np.einsum("ij,ij->i", verts - np.roll(verts, 1, axis=0), tangent) < -10 * tol):
        return np.zeros((0, 2))
    theta = np.arctan2(n[:, 1], n[:, 0])
    far = (np.searchsorted(ka, theta, side="right") - 1) % len(verts)
    far2 = (np.searchsorted(ka, theta - 2 * np.pi, side="right") - 1) % len(verts)
    for idx in (far, far2):
        if np.any(np.einsum("ij,ij->i", verts[idx], n) > e + 10 * tol):
            return np.zeros((0, 2))
    snap = 1e-12 * max(1.0, float(np.max(np.abs(verts))))
    verts = np.round(verts / snap) * snap
    return _convex_hull(verts)
