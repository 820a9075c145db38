"""``rebar verify``: compute the RBPOAs of every agent pair and write a certificate."""

from __future__ import annotations

import argparse
import sys

NAME = "verify"
HELP = "verify a policy set with ReBAR (one MILP per pair, direction and step); write a certificate"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar verify``."""
    parser.add_argument("--scenario", required=True, help="scenario name (see `rebar demo`)")
    parser.add_argument("--policies", nargs="+", required=True,
                        help="one .npz policy per agent, in agent order")  # fmt: skip
    parser.add_argument("--directions", type=int, default=40,
                        help="number of facet directions, evenly spaced from (1, 0) (default 40)")
    parser.add_argument("--steps", type=int, default=1, help="backward steps tau (default 1)")
    parser.add_argument("--next-state-in-domain", action="store_true",
                        help="also require the next state to lie in X (the released code's model)")
    parser.add_argument("--time-limit", type=float, default=None,
                        help="seconds per MILP (a stopped MILP still gives a sound, looser bound)")
    parser.add_argument("--pairs", nargs="*", default=None, metavar="I,J",
                        help="only these pairs (default: all)")
    parser.add_argument("--out", required=True, help="certificate path (JSON)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _parse_pairs(items, n):
    if items is None:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = []
    for item in items:
        try:
            i, j = (int(v) for v in item.split(","))
        except ValueError:
            raise ValueError(f"--pairs: expected I,J, got {item!r}") from None
        if not 0 <= i < j < n:
            raise ValueError(f"--pairs: need 0 <= I < J < {n}, got {item!r}")
        pairs.append((i, j))
    return pairs


def run(args: argparse.Namespace) -> int:
    """Verify, print a per-pair table, write the certificate (rewritten after every pair)."""
    from tqdm import tqdm

    from rebar_env.geometry import unit_directions
    from rebar_env.scenarios import make_scenario
    from shield.certificate import build_certificate, write_certificate
    from shield.network import load_network
    from shield.rebar import verify_pair

    system = make_scenario(args.scenario).system
    if len(args.policies) != system.n_agents:
        raise ValueError(
            f"--policies: scenario {args.scenario!r} has {system.n_agents} agents, got "
            f"{len(args.policies)} files"
        )
    nets = [load_network(p, input_dim=system.joint_state_dim) for p in args.policies]
    D = unit_directions(args.directions)
    pairs = _parse_pairs(args.pairs, system.n_agents)
    results = []
    bar = tqdm(total=len(pairs) * args.steps * len(D), unit="MILP", disable=args.no_progress,
               file=sys.stderr)  # fmt: skip

    def write():
        data = build_certificate(
            system, nets, args.policies, D, results, steps=args.steps,
            next_state_in_domain=args.next_state_in_domain, time_limit=args.time_limit,
        )  # fmt: skip
        write_certificate(args.out, data)
        return data

    for i, j in pairs:
        bar.set_description(f"pair ({i}, {j})")
        results.append(
            verify_pair(system, nets, i, j, D, args.steps, args.next_state_in_domain,
                        args.time_limit, bar.update)  # fmt: skip
        )
        data = write()
    bar.close()
    print(f"{'pair':>8} {'seconds':>8} {'binaries':>9} {'area':>9}  {'status':<12} verdict")
    for res in results:
        st = res.steps[0]
        poly = st.polygon
        area = "empty" if st.empty else ("unbounded" if poly is None else f"{poly.area:.3f}")
        stopped = sum(s == "time_limit" for s in st.status)
        status = f"{stopped} stopped" if stopped else ("infeasible" if st.empty else "optimal")
        verdict = "SAFE" if res.verified_safe else "not verified"
        print(f"{str(res.agents):>8} {res.seconds:8.1f} {st.binaries:>9} {area:>9}  "
              f"{status:<12} {verdict}")  # fmt: skip
        for k, later in enumerate(res.steps[1:], start=2):
            p = later.polygon
            a = "empty" if later.empty else ("unbounded" if p is None else f"{p.area:.3f}")
            print(f"{'':>8} step {k}: area {a}, inside collision set: {later.verified_safe}")
    print(f"system verified safe: {data['verified_safe']}  ->  {args.out}")
    return 0
