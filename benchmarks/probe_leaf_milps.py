"""What exact leaves would cost the cell search: a probe for the shared search of issue 17.

    .venv/bin/python benchmarks/probe_leaf_milps.py [--seconds 30] [--directions 12] [--leaves 15]

Runs the cell search (:func:`shield.verify.cells.cell_offsets`) on pair (0, 1) of
``vector-field-10`` with the paper's policies, then looks at the nodes it left open: per
direction, how many still lie more than 1e-3 below the best member found (each would need an
exact leaf to close the gap), and, for the lowest ``--leaves`` of two directions, the pair MILP
restricted to the node (the two agents' state boxes and measured boxes, interval bounds over
them, every other agent anywhere in X): its binaries, seconds and value against the node's cell
bound. A probe, not a verifier: it reads the search's open nodes through a hook on its node
store, and nothing it computes goes into a certificate.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from rebar_env import make_scenario, unit_directions
from shield.network import load_network
from shield.verify import cells
from shield.verify.bounds import interval_bounds
from shield.verify.milp import PairModel
from shield.verify.rebar import MIP_ABS_GAP, MIP_REL_GAP
from shield.verify.search import DirectionSolver
from shield.verify.uncertainty import Region, measurement_domain

POLICIES = (Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "rebar-policies"
            / "potential_field_10_agent_20")  # fmt: skip


def leaf_model(system, nets, i, j, nodes, n, target) -> PairModel:
    """The pair MILP over node ``n`` of the search (a superset of its states: sound)."""
    nx = system.state_dim
    ci, cj = nodes.ci, nodes.cj
    a, b = nodes.pi[n], nodes.pj[n]
    dlo, dhi = measurement_domain(system)
    s_lo, s_hi = system.x_low.reshape(-1).copy(), system.x_high.reshape(-1).copy()
    y_lo, y_hi = dlo.copy(), dhi.copy()
    for agent, cell, idx in ((i, ci, a), (j, cj, b)):
        own = slice(agent * nx, (agent + 1) * nx)
        s_lo[own], s_hi[own] = cell.lo[idx, :nx], cell.hi[idx, :nx]
        y_lo[own] = np.clip(cell.lo[idx, :nx] + cell.lo[idx, nx:], dlo[own], dhi[own]) - 1e-12
        y_hi[own] = np.clip(cell.hi[idx, :nx] + cell.hi[idx, nx:], dlo[own], dhi[own]) + 1e-12
    region = Region(s_lo, s_hi, cj.lo[b, :2] - ci.hi[a, :2], cj.hi[b, :2] - ci.lo[a, :2])
    bounds = {ag: interval_bounds(nets[ag].weights, nets[ag].biases, y_lo, y_hi) for ag in (i, j)}
    model = PairModel(system, nets, i, j, target, bounds, region=region)
    for y in model.y:  # the measured boxes of the node (the bounds above hold only there)
        model.arrays["col_lo"][y] = np.maximum(model.arrays["col_lo"][y], y_lo)
        model.arrays["col_hi"][y] = np.minimum(model.arrays["col_hi"][y], y_hi)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--directions", type=int, default=12)
    ap.add_argument("--leaves", type=int, default=15)
    args = ap.parse_args()
    system = make_scenario("vector-field-10").system
    nets = [load_network(POLICIES / f"avoid_agent_{k}.npz") for k in range(1, 11)]
    i, j = 0, 1
    D = unit_directions(args.directions)
    target = (system.collision.H, system.collision.d)
    store = {}
    init = cells._PairNodes.__init__

    def hook(self, *a, **k):
        init(self, *a, **k)
        store["nodes"] = self

    cells._PairNodes.__init__ = hook
    t0 = time.perf_counter()
    res = cells.cell_offsets(system, nets, i, j, D, target, time_limit=args.seconds)
    cells._PairNodes.__init__ = init
    nodes = store["nodes"]
    print(f"load {os.getloadavg()[0]:.1f}; cell search {time.perf_counter() - t0:.1f} s "
          f"({res.stopped_by}), {res.pairs} open nodes")  # fmt: skip
    lb, alive, up = nodes.lb, np.isfinite(nodes.lb[:, 0]), res.members_min
    need = [np.nonzero(alive & (lb[:, k] < up[k] - 1e-3))[0] for k in range(len(D))]
    print("gap to the best member per direction:", np.round(up - res.offsets, 3))
    print("open nodes more than 1e-3 below it, per direction:", [len(n) for n in need],
          "total", sum(len(n) for n in need))  # fmt: skip
    opts = dict(mip_rel_gap=MIP_REL_GAP, mip_abs_gap=MIP_ABS_GAP, time_limit=20.0)
    order = np.argsort([-len(n) for n in need])
    for k in (int(order[0]), int(order[-1])):
        lowest = need[k][np.argsort(lb[need[k], k])][: args.leaves]
        rows = []
        for n in lowest:
            t = time.perf_counter()
            model = leaf_model(system, nets, i, j, nodes, n, target)
            out = DirectionSolver(model, opts).solve(D[k])
            rows.append((time.perf_counter() - t, model.n_binaries, lb[n, k], out.dual_bound,
                         out.status))  # fmt: skip
        secs = [r[0] for r in rows]
        closed = sum(r[3] >= up[k] - 1e-3 for r in rows)
        print(f"direction {k}: {len(rows)} lowest leaves, binaries {min(r[1] for r in rows)}-"
              f"{max(r[1] for r in rows)}, seconds median {np.median(secs):.2f} "
              f"(max {max(secs):.2f}), closed against the member {closed}/{len(rows)}, "
              f"statuses {sorted({r[4] for r in rows})}; member {up[k]:.3f}, "
              f"cell bounds {min(r[2] for r in rows):.3f}..{max(r[2] for r in rows):.3f}, "
              f"leaf values {min(r[3] for r in rows):.3f}..{max(r[3] for r in rows):.3f}"
              )  # fmt: skip


if __name__ == "__main__":
    main()
