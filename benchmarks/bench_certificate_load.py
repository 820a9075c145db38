"""Certificate loading cost: wall time and peak memory of ``load_certificate`` by directions.

A synthetic certificate of ``rvo-pair-si`` (one pair, two steps; each step's offsets the
support of a polygon of the collision set's size in every direction, so every direction is a
facet, the worst case) is written for K directions and read back, which validates it: the
polygon of every step is built (:class:`rebar_env.geometry.Polygon`) and its containment in
the collision set tested. ``after`` is this tree's half-plane sweep; ``before`` swaps in the
previous vertex enumeration (every pairwise line intersection, as of 6b09db6) in the same
process, at the smaller K only (it needs ~50 K^2 bytes and K^3 work: 1,000 directions took
4.5 GB). Peak memory is Python's traced allocations (``tracemalloc``, numpy included).

Run: ``python benchmarks/bench_certificate_load.py [--directions 100 300 1000 10000]
[--before-max 300] [--json PATH]``. Figures are the best of 3 loads.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import tracemalloc

import numpy as np

import rebar_env.geometry as geometry
from rebar_env import Polygon, make_scenario, unit_directions
from shield.certificate import (
    PairEntry,
    StepEntry,
    build_certificate,
    load_certificate,
    step_verified_safe,
    write_certificate,
)
from shield.network import ReLUNetwork


def _pairwise_vertices(H, d):
    """The previous enumeration (6b09db6), kept here only to measure it."""
    m = H.shape[0]
    i, j = np.triu_indices(m, k=1)
    det = H[i, 0] * H[j, 1] - H[i, 1] * H[j, 0]
    ok = np.abs(det) > 1e-12
    i, j, det = i[ok], j[ok], det[ok]
    px = (d[i] * H[j, 1] - H[i, 1] * d[j]) / det
    py = (H[i, 0] * d[j] - d[i] * H[j, 0]) / det
    pts = np.stack([px, py], axis=1)
    scale = 1e-9 * max(1.0, float(np.max(np.abs(d))))
    pts = pts[np.all(pts @ H.T <= d + scale, axis=1)]
    if pts.shape[0] < 3:
        return np.zeros((0, 2))
    normals = H / np.linalg.norm(H, axis=1, keepdims=True)
    angles = np.sort(np.arctan2(normals[:, 1], normals[:, 0]))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    if np.max(gaps) >= np.pi - 1e-12:
        return np.zeros((0, 2))
    snap = 1e-12 * max(1.0, float(np.max(np.abs(pts))))
    return geometry._convex_hull(np.round(pts / snap) * snap)


def write_synthetic(folder: str, k: int) -> str:
    """A valid certificate of K directions (every one a facet) in ``folder``."""
    system = make_scenario("rvo-pair-si").system
    rng = np.random.default_rng(0)
    nets = [ReLUNetwork((rng.normal(size=(4, system.joint_state_dim)), rng.normal(size=(2, 4))),
                        (np.zeros(4), np.zeros(2))) for _ in range(2)]  # fmt: skip
    D = unit_directions(k)
    # a disc-like polygon (every direction a facet) of the collision set's size
    target = Polygon.from_vertices(0.8 * unit_directions(max(k, 8)) @ np.diag([1.0, 0.9]))
    offs = tuple(float(o) for o in target.support(D))
    safe = step_verified_safe(system.collision, D, offs, False)
    step = StepEntry(D, offs, False, ("optimal",) * k, safe)
    cert = build_certificate(system, nets, [None, None], D,
                             [PairEntry((0, 1), (step, step), 0.0, safe)], steps=2)  # fmt: skip
    return str(write_certificate(os.path.join(folder, f"cert-{k}.json"), cert))


def measure(path: str, repeats: int = 3) -> dict[str, float]:
    """Best wall time and peak traced memory of loading ``path``."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        load_certificate(path)
        best = min(best, time.perf_counter() - t)
    tracemalloc.start()
    load_certificate(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"seconds": best, "peak_mb": peak / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--directions", type=int, nargs="+", default=[100, 300, 1000, 10000])
    ap.add_argument("--before-max", type=int, default=300,
                    help="largest K to measure the previous enumeration at (memory ~50 K^2 B)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    sweep = geometry._halfplane_vertices
    with tempfile.TemporaryDirectory() as folder:
        for k in args.directions:
            path = write_synthetic(folder, k)
            row = {"directions": k, "file_kb": os.path.getsize(path) / 1e3,
                   "after": measure(path)}  # fmt: skip
            if k <= args.before_max:
                geometry._halfplane_vertices = _pairwise_vertices
                try:
                    row["before"] = measure(path)
                finally:
                    geometry._halfplane_vertices = sweep
            rows.append(row)
            a, b = row["after"], row.get("before")
            text = (f"K={k:>6} file {row['file_kb']:8.0f} kB  after {a['seconds']:8.4f} s "
                    f"{a['peak_mb']:8.1f} MB")  # fmt: skip
            if b is not None:
                text += (f"  before {b['seconds']:8.4f} s {b['peak_mb']:8.1f} MB  "
                         f"ratio time {b['seconds'] / a['seconds']:.0f}x, memory "
                         f"{b['peak_mb'] / a['peak_mb']:.0f}x")  # fmt: skip
            print(text, flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
