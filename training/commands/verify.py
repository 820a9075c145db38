"""``rebar verify``: ReBAR-MA over every agent pair (in parallel), written to a certificate.

Every pair ``i < j`` of the scenario is one sub-problem (the paper's Algorithm 2); the pairs run
on a local ``spawn`` process pool (default: all cores, ``--workers N``) or on a Ray cluster
(``--backend ray [--address ADDR]``). The certificate is rewritten atomically as each pair
finishes, so an interrupted run keeps every finished pair and ``--resume`` computes only the rest;
``--out`` is only replaced by a certificate holding every pair it held (progress goes to
``<stem>.partial.json`` until then), a certificate of another run there needs ``--force``, and a
lock on ``<out>.lock`` makes a second run on the same ``--out`` fail at once.
Finished pairs are also cached on disk (``--cache DIR``, default ``~/.cache/rebar``): re-verifying
after retraining one agent recomputes only the pairs involving that agent.

Examples::

    rebar verify --scenario circle-swap --n-agents 4 --policies runs/bc/agent_{0,1,2,3}.npz \\
        --directions 8 --out cert.json
    rebar verify ... --pairs 0-1,2-3 --out cert.json          # two pairs only
    rebar verify ... --resume --out cert.json                 # the rest, after an interruption
    rebar verify ... --backend ray --address auto --out cert.json
    rebar verify --scenario rvo-pair-si --policies onnx/agent_0.onnx onnx/agent_1.onnx ...

A policy file is an ``.npz`` of ``W0, b0, ...`` or an ONNX graph of ``Gemm`` (or ``MatMul`` +
``Add``) and ``Relu`` nodes (:mod:`shield.onnx`); the certificate records each file's path and
the sha256 of its weights, the same for both formats of one network.
"""

from __future__ import annotations

import argparse
import os
import sys

NAME = "verify"
HELP = "verify a policy set with ReBAR-MA (every agent pair, in parallel); write a certificate"
FLAGS = {"networks": "--policies", "policies": "--policies", "steps": "--steps", "out": "--out"}
"""Library fields -> this command's flags (error messages)."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar verify``."""
    parser.add_argument("--scenario", required=True, help="scenario name (see `rebar demo`)")
    parser.add_argument(
        "--n-agents",
        type=_positive_int,
        default=None,
        help="number of agents, for scenarios of any size (circle-swap, ...)",
    )
    parser.add_argument(
        "--policies",
        nargs="+",
        required=True,
        help="one policy file per agent, in agent order (.npz or .onnx)",
    )
    parser.add_argument(
        "--directions",
        type=int,
        default=40,
        help="number of facet directions, evenly spaced from (1, 0) (default 40, at most 10000)",
    )
    parser.add_argument("--steps", type=int, default=1, help="backward steps tau (default 1)")
    parser.add_argument(
        "--next-state-in-domain",
        action="store_true",
        help="also require the next state to lie in X (the released code's model)",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="seconds per MILP (a stopped MILP still gives a sound, looser bound; default: "
        "30 with --method auto, whose exact leaves then get 4x this a direction, none with "
        "milp); with --method cells, CPU seconds of the worker per step (default 60); with "
        "--method leaves, CPU seconds of the worker per direction (default 120)",
    )
    parser.add_argument(
        "--method",
        choices=("auto", "milp", "cells", "leaves"),
        default="auto",
        help="auto (default): exact MILPs within --time-limit; when two in a row stop there, "
        "the exact leaves on the step's other directions (each worker's part giving up at its "
        "first direction that does not close in time) and, where they do not close, the "
        "step's cell bound too (at most 60 s), the largest per direction; milp: exact MILPs "
        "only; "
        "cells: sound cell bounds over each agent's own state and noise, fast and looser, for "
        "policies that mostly look at their own agent (vector-field); leaves: the cell bound "
        "raised per direction by exact MILPs over single cell pairs until it is within 1e-3 of "
        "a witness (a vector-field-10 pair of the paper's policies: about 4 minutes on 2 cores)",
    )
    parser.add_argument(
        "--pairs",
        default=None,
        metavar="I-J[,I-J...]",
        help="only these pairs, e.g. 0-1,2-5 (default: all); the certificate "
        "still describes the whole system",
    )
    parser.add_argument("--out", required=True, help="certificate path (JSON)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the pairs already in --out (same system, policies, options) "
        "and verify only the others",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="start even when --out holds a certificate of another run (other policies, "
        "options...); it is replaced once the new certificate holds its pairs",
    )
    parser.add_argument(
        "--backend",
        choices=("process", "serial", "ray"),
        default="process",
        help="where pairs run: a local process pool (default), this process, or a Ray cluster",
    )
    parser.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="worker processes (default: all cores); with --backend ray, the "
        "CPUs of the local cluster it starts",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (e.g. auto, ray://host:10001); default: start a local one",
    )
    parser.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="pair cache folder (default: $REBAR_CACHE_DIR or ~/.cache/rebar)",
    )
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")  # fmt: skip


def status_summary(statuses: list[str], empty: bool) -> str:
    """The status column of one pair's first step: ``optimal`` only when every direction was
    solved to optimality; otherwise what bounds the others (``3 stopped``, ``cell bound``,
    ``optimal, 7 implied``), the weakest first."""
    if empty:
        return "infeasible"
    stopped = statuses.count("time_limit")
    cells = statuses.count("cell_bound")
    if stopped or (cells and cells < len(statuses)):
        parts = [f"{n} {what}" for n, what in ((stopped, "stopped"), (cells, "cell bound")) if n]
        return ", ".join(parts)
    if cells:
        return "cell bound"
    implied = statuses.count("implied")
    return f"optimal, {implied} implied" if implied else "optimal"


def run(args: argparse.Namespace) -> int:
    """Verify, print a per-pair table, write the certificate (rewritten after every pair)."""
    from rebar_env.geometry import unit_directions
    from rebar_env.scenarios import make_scenario
    from shield.certificate.schema import MAX_AGENTS, MAX_DIRECTIONS
    from shield.errors import ResumeError
    from shield.network import load_network
    from shield.verify import PairCache, VerifyOptions, parse_pairs, run_verification
    from shield.verify.run import partial_path

    # the limits first, before any work (a scenario of 10^6 agents or 10^7 directions)
    if not 3 <= args.directions <= MAX_DIRECTIONS:
        raise ValueError(f"--directions: need 3 to {MAX_DIRECTIONS}, got {args.directions}")
    for what, n in (("--n-agents", args.n_agents), ("--policies", len(args.policies))):
        if n is not None and n > MAX_AGENTS:
            raise ValueError(f"{what}: at most {MAX_AGENTS} agents, got {n}")
    if args.backend != "ray" and args.address is not None:
        raise ValueError("--address: only with --backend ray")
    if args.no_cache and args.cache is not None:
        raise ValueError("--cache and --no-cache: choose one")
    overrides = {} if args.n_agents is None else {"n_agents": args.n_agents}
    system = make_scenario(args.scenario, **overrides).system
    if len(args.policies) != system.n_agents:
        raise ValueError(
            f"--policies: scenario {args.scenario!r} has {system.n_agents} agents, got "
            f"{len(args.policies)} files"
        )
    pairs = parse_pairs(args.pairs, system.n_agents)
    options = VerifyOptions(steps=args.steps, next_state_in_domain=args.next_state_in_domain,
                            time_limit=args.time_limit, method=args.method)  # fmt: skip
    nets = [load_network(p, input_dim=system.joint_state_dim) for p in args.policies]
    D = unit_directions(args.directions)
    cache = None if args.no_cache else PairCache(args.cache)
    try:
        report = run_verification(
            system, nets, args.policies, D, args.out, pairs=pairs, options=options,
            resume=args.resume, backend=args.backend, workers=args.workers,
            address=args.address, cache=cache, progress=not args.no_progress, force=args.force,
        )  # fmt: skip
    except ResumeError as err:
        raise ValueError(f"--resume: {err.message}; use another --out or drop --resume") from None
    except KeyboardInterrupt:
        partial = partial_path(args.out)
        where = partial if partial.exists() else args.out
        if os.path.exists(where):
            print(f"interrupted: the finished pairs are in {where}; run again with --resume "
                  "to verify the rest", file=sys.stderr)  # fmt: skip
        else:
            print(f"interrupted before a pair finished: nothing written to {args.out}",
                  file=sys.stderr)  # fmt: skip
        return 130
    for note in report.notes:
        print(note, file=sys.stderr)
    cert = report.certificate
    source = {o.agents: o.source for o in report.outcomes}
    print(f"{'pair':>8} {'seconds':>8} {'binaries':>9} {'area':>9} {'max gap':>9}  "
          f"{'status':<19} {'from':<9} verdict")  # fmt: skip
    for entry in cert.entries:
        st = entry.steps[0]
        poly = st.polygon
        area = "empty" if st.empty else ("unbounded" if poly is None else f"{poly.area:.3f}")
        status = status_summary(list(st.status), st.empty)
        verdict = "SAFE" if entry.verified_safe else "not verified"
        binaries = "" if st.profile is None else st.profile.binaries
        gaps = [g for g in st.gaps() if g is not None]
        gap = "-" if not gaps else f"{max(gaps):.1e}"
        print(f"{str(entry.agents):>8} {entry.seconds:8.1f} {binaries:>9} {area:>9} {gap:>9}  "
              f"{status:<19} {source.get(entry.agents, '?'):<9} {verdict}")  # fmt: skip
        for k, later in enumerate(entry.steps[1:], start=2):
            p = later.polygon
            a = "empty" if later.empty else ("unbounded" if p is None else f"{p.area:.3f}")
            print(f"{'':>8} step {k}: area {a}, inside collision set: {later.verified_safe}")
    statuses = [st for e in cert.entries for step in e.steps for st in step.status]
    if "time_limit" in statuses:
        print(f"directions: {statuses.count('time_limit')} of {len(statuses)} bounded by a MILP "
              "stopped at its time limit (or left when the MILPs before it stopped there): "
              "their offsets are dual bounds (sound, looser)"
              f"{'' if args.method == 'auto' else '; --method auto adds the cell bound'}")
    if args.method == "auto" and "cell_bound" in statuses:
        print(f"directions: {statuses.count('cell_bound')} of {len(statuses)} bounded by the "
              "exact leaves or the cell bound, larger than their stopped MILP's; the max gap "
              "says how close (docs/verify.md)")  # fmt: skip
    missing = sum(w is None for e in cert.entries for step in e.steps if not step.empty
                  for w in (step.witnesses or (None,) * len(step.offsets)))  # fmt: skip
    print("max gap: the largest (witness value - offset) of the first step: how far an offset "
          "may lie below the exact minimum (a witness is a true member of the set, checked with "
          f"the policies){'' if not missing else f'; {missing} direction(s) without a witness'}")
    if "implied" in statuses:
        print(f"directions: {statuses.count('implied')} of {len(statuses)} implied by their two "
              "neighbours' offsets, without a MILP (at most 1e-4 below the optimum)")  # fmt: skip
    n_all = len(system.pairs)
    print(f"pairs: {len(cert.entries)}/{n_all} in the certificate ({report.count('computed')} "
          f"computed, {report.count('cached')} cached, {report.count('resumed')} resumed) in "
          f"{report.seconds:.1f} s [{report.backend}"
          f"{'' if not report.workers else f', {report.workers} worker'}"
          f"{'s' if (report.workers or 0) > 1 else ''}]")  # fmt: skip
    if not cert.complete:
        print("certificate incomplete: verify the other pairs (e.g. with --resume) for a "
              "system verdict")  # fmt: skip
    print(f"system verified safe: {cert.verified_safe}  ->  {report.path or args.out}")
    return 0
