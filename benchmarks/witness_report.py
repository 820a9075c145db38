"""The witnesses of a certificate: which directions lack one, the gaps, how far inside the target.

For every step of every pair: the directions without a witness, the gaps ``witness value -
offset`` (how far an offset may lie below the exact minimum), those above ``--gap``, and how far
inside its step's target each witness's next relative position lies when stepped by the real
policies fed ``float32`` measurements (the margin a witness keeps against rounding; a witness
outside it is not a member and would have been refused on load). The policies are the ones the
certificate records, hash-checked (:func:`shield.certificate.load_policies`, which also audits
every witness).

Run: ``python benchmarks/witness_report.py CERT.json [CERT.json ...] [--gap 1e-3]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from shield.certificate import load_certificate, load_policies
from shield.certificate.witness import step_target


def _inside(system, nets, agents, w, target) -> float:
    """How far inside ``target`` the witness ``w`` steps the pair (negative: outside)."""
    i, j = agents
    u = np.zeros((system.n_agents, system.control_dim))
    for slot, a in enumerate((i, j)):
        y = w.measurements[min(slot, len(w.measurements) - 1)].reshape(-1)
        u[a] = nets[a](y.astype(np.float32).astype(np.float64))
    nxt = system.step(w.state, u)
    H, d = target
    return float(-np.max(np.asarray(H) @ (nxt[j, :2] - nxt[i, :2]) - np.asarray(d)))


def report(path: str, gap: float) -> None:
    """Print the figures of one certificate (module docstring)."""
    cert = load_certificate(path)
    nets = load_policies(cert)
    system = cert.system
    total = missing = 0
    gaps, inside, over = [], [], []
    for entry in cert.entries:
        previous = None
        for s, step in enumerate(entry.steps):
            target = step_target(system.collision.H, system.collision.d, previous)
            previous = step
            if step.empty:
                continue
            ws = step.witnesses or (None,) * len(step.offsets)
            for k, (w, g) in enumerate(zip(ws, step.gaps(), strict=True)):
                total += 1
                if w is None:
                    missing += 1
                    continue
                inside.append(_inside(system, nets, entry.agents, w, target))
                if g is not None:
                    gaps.append(g)
                    if g > gap:
                        over.append((g, entry.agents, s + 1, k))
    print(f"{path}: {len(cert.entries)} pairs, {total} directions of non-empty steps")
    print(f"  without a witness: {missing}")
    if gaps:
        g = np.array(gaps)
        print(f"  gap <= {gap:g}: {int(np.sum(g <= gap))} of {len(g)}; largest {g.max():.3g}, "
              f"median {np.median(g):.3g}")  # fmt: skip
    if inside:
        print(f"  witnesses inside their target by: least {min(inside):.3g}, "
              f"median {np.median(inside):.3g}")  # fmt: skip
    for g, agents, s, k in sorted(over, reverse=True):
        print(f"  pair {agents} step {s} direction {k}: gap {g:.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("certificates", nargs="+")
    parser.add_argument("--gap", type=float, default=1e-3, help="list the gaps above this")
    args = parser.parse_args()
    for path in args.certificates:
        report(path, args.gap)


if __name__ == "__main__":
    main()
