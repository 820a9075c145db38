"""What exact leaves would cost the cell search: a probe for the shared search of issue 17.

    .venv/bin/python benchmarks/probe_leaf_milps.py [--seconds 30] [--directions 12] [--leaves 15]

Runs the cell search (:func:`shield.verify.cells.cell_offsets`) on pair (0, 1) of
``vector-field-10`` with the paper's policies, then looks at the nodes it left open: per
direction, how many still lie more than 1e-3 below the best member found (each would need an
exact leaf to close the gap), and, for the lowest ``--leaves`` of two directions, the pair MILP
restricted to the node (:meth:`shield.verify.cell_leaves.LeafLPs.node_model`: the two agents'
state and measured boxes, every other agent anywhere in X): its binaries, seconds and value
against the node's cell bound. A probe, not a verifier: it reads the search's open nodes
through a hook on its node store, and nothing it computes goes into a certificate.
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
from shield.verify.cell_leaves import LeafLPs
from shield.verify.rebar import MIP_ABS_GAP, MIP_REL_GAP
from shield.verify.search import DirectionSolver

POLICIES = (Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "rebar-policies"
            / "potential_field_10_agent_20")  # fmt: skip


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
    leaves = LeafLPs(system, nets, i, j, target)
    opts = dict(mip_rel_gap=MIP_REL_GAP, mip_abs_gap=MIP_ABS_GAP, time_limit=20.0)
    order = np.argsort([-len(n) for n in need])
    for k in (int(order[0]), int(order[-1])):
        lowest = need[k][np.argsort(lb[need[k], k])][: args.leaves]
        rows = []
        for n in lowest:
            t = time.perf_counter()
            model = leaves.node_model(nodes.ci, nodes.cj, nodes.pi[n], nodes.pj[n], relax=False)
            out = DirectionSolver(model, opts).solve(D[k])
            value = np.inf if out.status == "infeasible" else out.dual_bound  # nothing reaches
            rows.append((time.perf_counter() - t, model.n_binaries, lb[n, k], value, out.status))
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
