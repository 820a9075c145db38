"""ReBAR-MA at scale: every agent pair in parallel, resumable, with a content-hash cache.

The paper's Algorithm 2 splits an N-agent system into its ``N (N - 1) / 2`` pair sub-problems,
each solved by :func:`shield.rebar.verify_pair` (a pure function), "in parallel". This module is
that loop:

* **backends** -- ``"serial"`` (in this process), ``"process"`` (a pool of ``spawn``-ed worker
  processes, one HiGHS model at a time per process: HiGHS's thread scheduler is process-global and
  neither HiGHS nor torch survive ``fork`` well) and ``"ray"`` (the same pair task on a Ray
  cluster, local or ``address=...``). The certificate is the same whichever backend runs it: the
  pairs are written in :attr:`~rebar_env.system.MultiAgentSystem.pairs` order whatever order they
  finish in, and only the timing fields (``created``, a pair's ``seconds``, a step's ``profile``)
  differ between runs (see :func:`strip_timings`).
* **incremental certificate** -- the certificate file is rewritten atomically
  (:func:`shield.certificate.write_certificate`, ``complete: false`` until the last pair) every
  time a pair finishes, so an interrupted run (Ctrl-C or a killed process) loses at most the
  pairs in flight;
* **resume** -- ``resume=True`` keeps the pairs already in the certificate file and computes only
  the others, after checking the file is for the same system (content hash), the same policies
  (sha256 per agent), directions, steps and options; a file for anything else is refused;
* **cache** -- :class:`PairCache` stores each finished pair under a key that fixes its MILP
  completely (:func:`pair_cache_key`): the system hash, the number of agents and the joint-state
  layout, *which* agents ``i`` and ``j`` are, the sha256 of their two policies, the directions,
  the options and a hash of the verifier's own source. The pair MILP uses the policies of ``i``
  and ``j`` only (every policy reads the whole joint state in agent order, so the indices are part
  of the key), hence changing one agent's policy is a cache miss for exactly the pairs involving
  that agent and a hit for every other.

Entry points: :func:`run_verification` (what ``rebar verify`` calls: the certificate file, resume,
cache, progress bars) and :func:`verify_pairs` (the scheduler alone, returning pair entries).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import pickle
import queue
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.files import atomic_write
from rebar_env.system import MultiAgentSystem
from shield.certificate import (
    build_certificate,
    load_certificate,
    validate_certificate,
    write_certificate,
)
from shield.network import ReLUNetwork
from shield.rebar import METHODS, MIP_ABS_GAP, MIP_REL_GAP, verify_pair

__all__ = [
    "BACKENDS",
    "CACHE_FORMAT",
    "CACHE_VERSION",
    "PairCache",
    "PairOutcome",
    "RunReport",
    "VerifyOptions",
    "default_cache_dir",
    "default_workers",
    "pair_cache_key",
    "parse_pairs",
    "run_verification",
    "strip_timings",
    "verifier_source_hash",
    "verify_pairs",
]

Backend = Literal["serial", "process", "ray"]
BACKENDS: tuple[str, ...] = ("serial", "process", "ray")
"""The pair schedulers: in this process, a ``spawn`` process pool, a Ray cluster."""

CACHE_FORMAT = "rebar-pair-cache"
CACHE_VERSION = 1
JOINT_STATE_LAYOUT = "agent-major joint state, per agent [x, y, vx, vy]; policies read all of it"
"""Part of every cache key: the input layout every policy sees (permutation-sensitive)."""

_VERIFIER_SOURCES = (
    ("shield", "milp.py"),
    ("shield", "rebar.py"),
    ("shield", "bounds.py"),
    ("shield", "highs.py"),
    ("shield", "search.py"),
    ("shield", "cells.py"),
    ("shield", "crown.py"),
    ("shield", "rbpua.py"),
    ("shield", "network.py"),
    ("rebar_env", "system.py"),
    ("rebar_env", "geometry.py"),
)
_POLL_SECONDS = 0.2


# -- options -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifyOptions:
    """The options of a pair verification (everything but the system, policies and directions).

    They are written into the certificate's ``options`` and into every cache key: two runs agree
    on a pair only if they agree on all of them.

    :param steps: backward steps ``tau >= 1`` per pair.
    :param next_state_in_domain: also require the next states to lie in X (released code's model).
    :param time_limit: seconds per MILP (``None``: no limit); a stopped MILP keeps a sound bound.
        Note that a time-limited result depends on the machine's speed and load.
    :param mip_rel_gap: HiGHS relative MIP gap.
    :param mip_abs_gap: HiGHS absolute MIP gap.
    :param obbt: tighten the neuron bounds by LPs before the MILPs.
    :param method: ``"milp"`` (exact) or ``"cells"`` (:mod:`shield.cells`; ``time_limit`` is then
        the seconds per step).
    """

    steps: int = 1
    next_state_in_domain: bool = False
    time_limit: float | None = None
    mip_rel_gap: float = MIP_REL_GAP
    mip_abs_gap: float = MIP_ABS_GAP
    obbt: bool = True
    method: str = "milp"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {METHODS}, got {self.method!r}")
        if isinstance(self.steps, bool) or int(self.steps) != self.steps or self.steps < 1:
            raise ValueError(f"steps: need a whole number >= 1, got {self.steps!r}")
        object.__setattr__(self, "steps", int(self.steps))
        if self.time_limit is not None:
            t = float(self.time_limit)
            if not math.isfinite(t) or t <= 0:
                raise ValueError(f"time_limit: must be positive seconds, got {self.time_limit!r}")
            object.__setattr__(self, "time_limit", t)
        for name in ("mip_rel_gap", "mip_abs_gap"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name}: must be finite and >= 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "next_state_in_domain", bool(self.next_state_in_domain))
        object.__setattr__(self, "obbt", bool(self.obbt))

    def verify_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`shield.rebar.verify_pair` these options stand for."""
        return {
            "steps": self.steps,
            "next_state_in_domain": self.next_state_in_domain,
            "time_limit": self.time_limit,
            "mip_rel_gap": self.mip_rel_gap,
            "mip_abs_gap": self.mip_abs_gap,
            "obbt": self.obbt,
            "method": self.method,
        }

    def extra_options(self) -> dict[str, Any]:
        """The options :func:`shield.certificate.build_certificate` records beyond its own."""
        if self.method == "cells":  # the MILP's options play no part
            return {"method": "cells", "margin": CELL_MARGIN_RULE}
        return {"mip_rel_gap": self.mip_rel_gap, "mip_abs_gap": self.mip_abs_gap,
                "obbt": self.obbt, "method": self.method}  # fmt: skip

    def certificate(
        self,
        system: MultiAgentSystem,
        networks: Sequence[ReLUNetwork],
        policy_paths: Sequence[str | os.PathLike | None],
        directions: NDArray[np.float64],
        pairs: Sequence[dict],
    ) -> dict[str, Any]:
        """:func:`shield.certificate.build_certificate` with these options."""
        return build_certificate(
            system, networks, policy_paths, directions, pairs, steps=self.steps,
            next_state_in_domain=self.next_state_in_domain, time_limit=self.time_limit,
            extra_options=self.extra_options(),
        )  # fmt: skip


CELL_MARGIN_RULE = "offset = cell_bound - 1e-6 * (1 + |cell_bound|)"
"""The certificate's ``margin`` for ``method="cells"`` (:func:`shield.rebar.offset_margin`)."""


def _directions(directions: ArrayLike) -> NDArray[np.float64]:
    D = np.asarray(directions, dtype=np.float64)
    if D.ndim != 2 or D.shape[1] != 2 or D.shape[0] < 3 or not np.all(np.isfinite(D)):
        raise ValueError(f"directions: expected a finite (K >= 3, 2) array, got shape {D.shape}")
    return D


def _check_networks(system: MultiAgentSystem, networks: Sequence[ReLUNetwork]) -> None:
    if len(networks) != system.n_agents:
        raise ValueError(
            f"networks: need one policy per agent ({system.n_agents}), got {len(networks)}"
        )
    for a, net in enumerate(networks):
        if not isinstance(net, ReLUNetwork):
            raise ValueError(f"networks[{a}]: expected a ReLUNetwork, got {type(net).__name__}")
        if net.input_dim != system.joint_state_dim:
            raise ValueError(
                f"networks[{a}] ({net.source}): takes {net.input_dim} inputs, the joint state "
                f"of {system.n_agents} agents has {system.joint_state_dim}"
            )


# -- pairs ---------------------------------------------------------------------------------------


def parse_pairs(spec: str | None, n_agents: int) -> list[tuple[int, int]]:
    """Parse a pair list such as ``"0-1,2-5"`` (``None`` or ``"all"``: every pair).

    :param spec: comma-separated ``I-J`` items, agent indices with ``I < J``.
    :param n_agents: the number of agents of the system.
    :return: the pairs in :attr:`MultiAgentSystem.pairs` order.
    :raises ValueError: bad syntax, an index outside ``0..N-1``, ``I >= J`` or a repeated pair.
    """
    all_pairs = [(i, j) for i in range(n_agents) for j in range(i + 1, n_agents)]
    if spec is None or spec.strip().lower() == "all":
        return all_pairs
    items = [t.strip() for t in spec.split(",")]
    if not spec.strip() or any(not t for t in items):
        raise ValueError(f"--pairs: empty item in {spec!r}; expected e.g. '0-1,2-5'")
    seen: set[tuple[int, int]] = set()
    for item in items:
        parts = item.split("-")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(
                f"--pairs: {item!r} is not I-J (two agent indices joined by '-', e.g. '0-1')"
            )
        i, j = int(parts[0]), int(parts[1])
        for a in (i, j):
            if a >= n_agents:
                raise ValueError(
                    f"--pairs: agent {a} in {item!r} does not exist (the system has {n_agents} "
                    f"agents, 0..{n_agents - 1})"
                )
        if i == j:
            raise ValueError(f"--pairs: {item!r} pairs agent {i} with itself")
        if i > j:
            raise ValueError(f"--pairs: write {item!r} as '{j}-{i}' (pairs are I-J with I < J)")
        if (i, j) in seen:
            raise ValueError(f"--pairs: pair {item!r} is listed twice")
        seen.add((i, j))
    return [p for p in all_pairs if p in seen]


def _check_pairs(system: MultiAgentSystem, pairs: Iterable[tuple[int, int]] | None) -> list:
    if pairs is None:
        return list(system.pairs)
    order = {p: k for k, p in enumerate(system.pairs)}
    out = []
    for p in pairs:
        pair = (int(p[0]), int(p[1]))
        if pair not in order:
            raise ValueError(
                f"pairs: {tuple(p)} is not a pair of the system (need 0 <= i < j < "
                f"{system.n_agents})"
            )
        if pair in out:
            raise ValueError(f"pairs: {pair} is listed twice")
        out.append(pair)
    return sorted(out, key=order.__getitem__)


# -- cache ---------------------------------------------------------------------------------------

_source_hash: str | None = None


def verifier_source_hash() -> str:
    """sha256 of the verifier's source files (MILP encoding, bounds, ReBAR, system, geometry).

    Read once, when this module is imported (just after the verifier itself). Part of every cache
    key, so a cached pair is only reused by the very code that computed it; workers compare it
    with their parent's, so a run never mixes pairs computed by two versions of the verifier
    (e.g. when a source file is edited while a long run spawns its workers).
    """
    global _source_hash
    if _source_hash is None:
        root = Path(__file__).resolve().parents[1]
        digest = hashlib.sha256()
        for package, name in _VERIFIER_SOURCES:
            path = root / package / name
            digest.update(f"{package}/{name}\0".encode())
            digest.update(path.read_bytes() if path.is_file() else b"<missing>")
        _source_hash = digest.hexdigest()
    return _source_hash


def _key_fields(
    system_hash: str,
    n_agents: int,
    i: int,
    j: int,
    policy_i: str,
    policy_j: str,
    directions: NDArray[np.float64],
    options: VerifyOptions,
) -> dict[str, Any]:
    return {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "verifier": verifier_source_hash(),
        "system_hash": system_hash,
        "n_agents": int(n_agents),
        "layout": JOINT_STATE_LAYOUT,
        "agents": [int(i), int(j)],
        "policies": [policy_i, policy_j],
        "directions": np.asarray(directions, dtype=np.float64).tolist(),
        "options": options.verify_kwargs(),
    }


def pair_cache_key(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    directions: ArrayLike,
    options: VerifyOptions,
) -> str:
    """The cache key of pair ``(i, j)``: sha256 of everything its MILPs depend on.

    The fields are the system's content hash, the number of agents and the joint-state layout,
    the agent indices ``i`` and ``j`` (every policy reads the joint state in agent order, so the
    same two policies at other indices are a different MILP), the sha256 of the policies of
    ``i`` and ``j`` (the only policies in the pair MILP), the directions (exact float64 values),
    every option of :class:`VerifyOptions`, and :func:`verifier_source_hash`.

    :param system: the system.
    :param networks: one policy per agent.
    :param i: first agent.
    :param j: second agent.
    :param directions: ``(K, 2)`` directions.
    :param options: the verification options.
    """
    fields = _key_fields(
        system.content_hash(), system.n_agents, i, j, networks[i].sha256(), networks[j].sha256(),
        _directions(directions), options,
    )  # fmt: skip
    return _hash_fields(fields)


def _hash_fields(fields: dict[str, Any]) -> str:
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def default_cache_dir() -> Path:
    """``$REBAR_CACHE_DIR``, else ``$XDG_CACHE_HOME/rebar``, else ``~/.cache/rebar``."""
    if os.environ.get("REBAR_CACHE_DIR"):
        return Path(os.environ["REBAR_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rebar"


def _atomic_json(path: Path, data: Any) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")

    atomic_write(path, write, suffix=".json")


class PairCache:
    """Finished pairs on disk, one JSON file per key (``<root>/pairs/<key[:2]>/<key>.json``).

    Every file holds the key's fields in the clear (what was verified: system hash, agents,
    policy hashes, directions, options) and the certificate's pair entry. Files are written
    atomically; a file that does not parse, or whose fields do not hash to its name, or whose
    entry is not for the pair asked for, is a miss (and is overwritten by the next result).

    :param root: the cache folder (default :func:`default_cache_dir`).
    """

    def __init__(self, root: str | os.PathLike | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"cache: {self.root} exists and is not a folder")

    def path(self, key: str) -> Path:
        """The file of ``key``."""
        if len(key) != 64 or any(ch not in "0123456789abcdef" for ch in key):
            raise ValueError(f"cache: {key!r} is not a sha256 hex key")
        return self.root / "pairs" / key[:2] / f"{key}.json"

    def get(self, key: str, agents: tuple[int, int]) -> dict[str, Any] | None:
        """The cached pair entry of ``key`` (``None`` on a miss).

        :param key: from :func:`pair_cache_key`.
        :param agents: the pair the caller expects (checked against the entry).
        """
        path = self.path(key)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if (
            not isinstance(data, dict)
            or data.get("format") != CACHE_FORMAT
            or data.get("version") != CACHE_VERSION
            or not isinstance(data.get("key_fields"), dict)
            or _hash_fields(data["key_fields"]) != key
            or not isinstance(data.get("pair"), dict)
            or data["pair"].get("agents") != [int(agents[0]), int(agents[1])]
        ):
            return None
        return data["pair"]

    def put(self, key: str, fields: dict[str, Any], entry: dict[str, Any]) -> Path:
        """Store a finished pair atomically.

        :param key: the key (must be the hash of ``fields``).
        :param fields: the key's fields (:func:`pair_cache_key`'s inputs, written in the clear).
        :param entry: the certificate's pair entry.
        """
        if _hash_fields(fields) != key:
            raise ValueError("cache: the key is not the hash of its fields")
        path = self.path(key)
        _atomic_json(
            path, {"format": CACHE_FORMAT, "version": CACHE_VERSION, "key": key,
                   "key_fields": fields, "pair": entry},
        )  # fmt: skip
        return path

    def __repr__(self) -> str:
        return f"PairCache({str(self.root)!r})"


# -- workers -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Context:
    """What every pair task needs; pickled once per worker process (or put once into Ray)."""

    system: MultiAgentSystem
    networks: tuple[ReLUNetwork, ...]
    directions: NDArray[np.float64]
    options: VerifyOptions
    source_hash: str = ""


_banner_done = False


def _swallow_highs_banner() -> None:
    """Construct one ``Highs`` with stdout closed, once per process: HiGHS prints its banner at
    the first construction (in C++, before any option can be set), once per worker otherwise."""
    global _banner_done
    if _banner_done:
        return
    _banner_done = True
    import highspy

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _solve(ctx: _Context, i: int, j: int, progress: Callable[[int], Any] | None) -> dict:
    if ctx.source_hash and ctx.source_hash != verifier_source_hash():
        raise RuntimeError(
            f"pair ({i}, {j}): this worker (pid {os.getpid()}) imported another version of the "
            "verifier than the process that started the run (were shield/ or rebar_env/ sources "
            "edited during the run?); restart the run (with --resume to keep finished pairs)"
        )
    _swallow_highs_banner()
    res = verify_pair(
        ctx.system, ctx.networks, i, j, ctx.directions, progress=progress,
        **ctx.options.verify_kwargs(),
    )  # fmt: skip
    return res.to_dict()


def _worker_main(ctx: _Context, tasks: Any, results: Any, milp_progress: bool) -> None:
    """A pool worker: pairs from ``tasks`` until ``None``; messages to ``results``.

    Messages: ``("start", pair, pid)``, ``("milp", n)``, ``("done", pair, entry)`` and
    ``("error", pair, pid, exception, traceback)``. SIGINT is ignored: the parent decides (and
    terminates the workers); a worker whose parent died stops before its next pair.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    pid, parent = os.getpid(), os.getppid()
    report = (lambda n: results.put(("milp", int(n)))) if milp_progress else None
    while True:
        if os.getppid() != parent:  # the parent was killed: nobody will read the result
            return
        item = tasks.get()
        if item is None:
            return
        i, j = item
        results.put(("start", (i, j), pid))
        try:
            entry = _solve(ctx, i, j, report)
        except Exception as err:  # sent to the parent, which re-raises it
            tb = traceback.format_exc()
            try:
                pickle.dumps(err)
            except Exception:
                err = RuntimeError(f"{type(err).__name__}: {err}")
            results.put(("error", (i, j), pid, err, tb))
            return
        results.put(("done", (i, j), entry))


def _ray_task(ctx: _Context, i: int, j: int) -> dict:
    """The Ray pair task (same work as a pool worker's)."""
    return _solve(ctx, i, j, None)


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


OnDone = Callable[[tuple[int, int], dict], Any]


def _run_serial(ctx: _Context, todo: list, on_done: OnDone, on_milp: Callable | None) -> None:
    for i, j in todo:
        on_done((i, j), _solve(ctx, i, j, on_milp))


def _run_processes(
    ctx: _Context, todo: list, workers: int, on_done: OnDone, on_milp: Callable | None
) -> None:
    mp = multiprocessing.get_context("spawn")
    tasks, results = mp.Queue(), mp.Queue()
    n = min(workers, len(todo))
    for pair in todo:
        tasks.put(pair)
    for _ in range(n):
        tasks.put(None)
    procs = [
        mp.Process(
            target=_worker_main,
            args=(ctx, tasks, results, on_milp is not None),
            name=f"rebar-pair-worker-{k}",
            daemon=True,
        )  # fmt: skip
        for k in range(n)
    ]
    for p in procs:
        p.start()
    remaining = set(todo)
    running: dict[int, tuple[int, int]] = {}
    idle_polls = 0
    try:
        while remaining:
            try:
                msg = results.get(timeout=_POLL_SECONDS)
            except queue.Empty:
                # a crashed worker loses its pair in flight; the others carry on. When no worker
                # is left (checked over a few polls, so late messages are still read), stop.
                if any(p.is_alive() for p in procs):
                    idle_polls = 0
                    continue
                idle_polls += 1
                if idle_polls < 3:
                    continue
                lost = sorted(running[p.pid] for p in procs if p.exitcode and p.pid in running)
                raise RuntimeError(
                    f"pair workers exited (exit codes {[p.exitcode for p in procs]}) with "
                    f"{len(remaining)} pair(s) unfinished; pairs in flight lost: {lost}; the "
                    "finished pairs are kept (resume to compute the rest)"
                ) from None
            idle_polls = 0
            kind = msg[0]
            if kind == "milp":
                on_milp(msg[1])  # type: ignore[misc]
            elif kind == "start":
                running[msg[2]] = msg[1]
            elif kind == "done":
                remaining.discard(msg[1])
                running = {pid: pr for pid, pr in running.items() if pr != msg[1]}
                on_done(msg[1], msg[2])
            elif kind == "error":
                _, pair, pid, err, tb = msg
                err.add_note(f"while verifying pair {pair} in worker {pid}:\n{tb}")
                raise err
    finally:
        for p in procs:
            if remaining and p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
        for q in (tasks, results):
            q.cancel_join_thread()
            q.close()


def _run_ray(
    ctx: _Context, todo: list, workers: int | None, address: str | None, on_done: OnDone
) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError(
            "backend 'ray': ray is not installed (pip install 'rebar-env[ray]')"
        ) from None
    started = False
    if not ray.is_initialized():
        init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                "logging_level": "ERROR"}  # fmt: skip
        if address is not None:
            init["address"] = address
        elif workers is not None:
            init["num_cpus"] = int(workers)
        ray.init(**init)
        started = True
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    ctx_ref = ray.put(ctx)
    pending = {remote.remote(ctx_ref, i, j): (i, j) for i, j in todo}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pair = pending.pop(ref)
                on_done(pair, ray.get(ref))
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# -- the scheduler -------------------------------------------------------------------------------


def verify_pairs(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    directions: ArrayLike,
    pairs: Iterable[tuple[int, int]] | None = None,
    options: VerifyOptions | None = None,
    *,
    backend: Backend = "process",
    workers: int | None = None,
    address: str | None = None,
    on_pair: OnDone | None = None,
    milp_progress: Callable[[int], Any] | None = None,
) -> dict[tuple[int, int], dict]:
    """Verify ``pairs`` (default: all) with ``backend``; the certificate pair entries.

    :param system: the system description.
    :param networks: one policy per agent, in agent order.
    :param directions: ``(K, 2)`` directions.
    :param pairs: the pairs to verify (``i < j``), any order.
    :param options: :class:`VerifyOptions` (default: the defaults).
    :param backend: ``"serial"``, ``"process"`` (a ``spawn`` pool; with one worker or a single
        pair to do, the work runs in this process instead) or ``"ray"``.
    :param workers: processes (default: all cores); with Ray, the CPUs of a cluster started here
        (ignored with ``address``).
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); default: use the
        running Ray, else start a local one.
    :param on_pair: called in this process with ``((i, j), entry)`` as each pair finishes.
    :param milp_progress: called with the number of MILPs finished (serial and process backends).
    :return: ``{(i, j): entry}`` in :attr:`MultiAgentSystem.pairs` order.
    """
    options = options or VerifyOptions()
    _check_networks(system, networks)
    D = _directions(directions)
    todo = _check_pairs(system, pairs)
    if backend not in BACKENDS:
        raise ValueError(f"backend: unknown {backend!r}; known: {', '.join(BACKENDS)}")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers
                                or workers < 1):  # fmt: skip
        raise ValueError(f"workers: need a whole number >= 1, got {workers!r}")
    ctx = _Context(system, tuple(networks), D, options, verifier_source_hash())
    out: dict[tuple[int, int], dict] = {}

    def done(pair: tuple[int, int], entry: dict) -> None:
        out[pair] = entry
        if on_pair is not None:
            on_pair(pair, entry)

    if not todo:
        pass
    elif backend == "ray":
        _run_ray(ctx, todo, workers, address, done)
    else:
        n = default_workers() if workers is None else int(workers)
        if backend == "serial" or n == 1 or len(todo) == 1:
            _run_serial(ctx, todo, done, milp_progress)
        else:
            _run_processes(ctx, todo, n, done, milp_progress)
    return {p: out[p] for p in todo if p in out}


# -- the run: certificate file, resume, cache ----------------------------------------------------


@dataclass(frozen=True)
class PairOutcome:
    """Where a pair of a run's certificate came from.

    :param agents: ``(i, j)``.
    :param source: ``"computed"`` (verified in this run), ``"cached"`` (from the cache) or
        ``"resumed"`` (already in the certificate file).
    :param entry: the certificate's pair entry.
    """

    agents: tuple[int, int]
    source: Literal["computed", "cached", "resumed"]
    entry: dict


@dataclass
class RunReport:
    """The result of :func:`run_verification`.

    :param certificate: the certificate dictionary as last written.
    :param outcomes: one per pair in the certificate, in system order.
    :param seconds: wall time of the run.
    :param backend: the backend used.
    :param workers: the workers used (``None``: Ray's choice).
    :param cache_dir: the cache folder used (``None``: no cache).
    :param notes: things the caller may want to print (a missing file to resume, a damaged
        cache entry...).
    """

    certificate: dict
    outcomes: list[PairOutcome]
    seconds: float
    backend: str
    workers: int | None
    cache_dir: str | None = None
    notes: list[str] = field(default_factory=list)

    def count(self, source: str) -> int:
        """How many pairs came from ``source`` (``computed``/``cached``/``resumed``)."""
        return sum(o.source == source for o in self.outcomes)

    def pairs(self, source: str) -> list[tuple[int, int]]:
        """The pairs that came from ``source``."""
        return [o.agents for o in self.outcomes if o.source == source]


def _check_resumable(template: dict, data: dict, path: Path) -> None:
    """Refuse a certificate computed for another system, other policies or other options."""
    where = f"--resume: {path}"
    if data["system_hash"] != template["system_hash"]:
        raise ValueError(
            f"{where} is for another system (system_hash {data['system_hash'][:12]}..., this run "
            f"{template['system_hash'][:12]}...); use another --out or drop --resume"
        )
    for a, (old, new) in enumerate(zip(data["policies"], template["policies"], strict=True)):
        if old["sha256"] != new["sha256"]:
            raise ValueError(
                f"{where} was computed for another policy of agent {a} (sha256 "
                f"{old['sha256'][:12]}..., this run {new['sha256'][:12]}... from {new['path']}); "
                "verify afresh (the cache still reuses the unchanged pairs)"
            )
    if data["directions"] != template["directions"]:
        raise ValueError(
            f"{where} used other directions ({len(data['directions'])} of them, this run "
            f"{len(template['directions'])})"
        )
    old_opt, new_opt = data["options"], template["options"]
    for name in sorted(set(old_opt) | set(new_opt)):
        if old_opt.get(name, "<absent>") != new_opt.get(name, "<absent>"):
            raise ValueError(
                f"{where} used option {name}={old_opt.get(name, '<absent>')!r}, this run "
                f"{new_opt.get(name, '<absent>')!r}"
            )


def _valid_entry(template: dict, entry: dict) -> bool:
    """Whether ``entry`` is a valid pair entry of the certificate ``template`` describes."""
    try:
        validate_certificate({**template, "pairs": [entry], "complete": False,
                              "verified_safe": False})  # fmt: skip
    except (ValueError, TypeError, KeyError):
        return False
    return True


def run_verification(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    policy_paths: Sequence[str | os.PathLike | None],
    directions: ArrayLike,
    out: str | os.PathLike,
    *,
    pairs: Iterable[tuple[int, int]] | None = None,
    options: VerifyOptions | None = None,
    resume: bool = False,
    backend: Backend = "process",
    workers: int | None = None,
    address: str | None = None,
    cache: PairCache | None = None,
    progress: bool = False,
) -> RunReport:
    """ReBAR-MA: verify pairs in parallel and keep the certificate file up to date as they finish.

    The certificate at ``out`` is written before the first pair is dispatched (with the resumed
    and cached pairs) and rewritten atomically after every finished pair, with the pairs in
    system order and ``complete: false`` until every pair of the system is in it. An interrupt
    (``KeyboardInterrupt``) or a crash propagates after the workers are stopped; the file then
    holds every pair finished before it.

    :param system: the system description.
    :param networks: one policy per agent.
    :param policy_paths: where each policy came from (recorded; ``None`` if from memory).
    :param directions: ``(K, 2)`` directions.
    :param out: the certificate path.
    :param pairs: the pairs to verify (default: all). With ``resume``, pairs already in the file
        are kept whether listed or not.
    :param options: :class:`VerifyOptions`.
    :param resume: keep the pairs of an existing certificate at ``out`` (which must be for the
        same system, policies, directions and options: otherwise ``ValueError``).
    :param backend: see :func:`verify_pairs`.
    :param workers: see :func:`verify_pairs`.
    :param address: Ray cluster address.
    :param cache: reuse and store pairs in this :class:`PairCache` (``None``: no cache).
    :param progress: show tqdm bars (pairs; MILPs for the serial and process backends).
    :raises ValueError: bad inputs or a certificate that cannot be resumed.
    """
    t0 = time.perf_counter()
    options = options or VerifyOptions()
    _check_networks(system, networks)
    D = _directions(directions)
    wanted = _check_pairs(system, pairs)
    out = Path(out)
    template = options.certificate(system, networks, policy_paths, D, [])
    notes: list[str] = []
    entries: dict[tuple[int, int], dict] = {}
    sources: dict[tuple[int, int], str] = {}
    if resume:
        if out.exists():
            cert = load_certificate(out)
            _check_resumable(template, cert.data, out)
            for e in cert.entries:
                entries[e.agents] = e.raw
                sources[e.agents] = "resumed"
        else:
            notes.append(f"--resume: {out} does not exist yet; starting afresh")
    keys: dict[tuple[int, int], tuple[str, dict]] = {}
    sys_hash = template["system_hash"]
    shas = [p["sha256"] for p in template["policies"]]
    todo = []
    for i, j in wanted:
        if (i, j) in entries:
            continue
        fields = _key_fields(sys_hash, system.n_agents, i, j, shas[i], shas[j], D, options)
        key = _hash_fields(fields)
        keys[(i, j)] = (key, fields)
        hit = cache.get(key, (i, j)) if cache is not None else None
        if hit is not None and not _valid_entry(template, hit):
            notes.append(f"cache: entry {key[:12]}... for pair {(i, j)} is invalid; recomputed")
            hit = None
        if hit is not None:
            entries[(i, j)] = hit
            sources[(i, j)] = "cached"
        else:
            todo.append((i, j))
    order = {p: k for k, p in enumerate(system.pairs)}

    def write() -> dict:
        ordered = [entries[p] for p in sorted(entries, key=order.__getitem__)]
        data = options.certificate(system, networks, policy_paths, D, ordered)
        write_certificate(out, data)
        return data

    data = write()
    bars = _Bars(len(wanted), len(wanted) - len(todo), len(todo) * options.steps * len(D),
                 enabled=progress, milp=backend != "ray")  # fmt: skip

    def on_pair(pair: tuple[int, int], entry: dict) -> None:
        nonlocal data
        entries[pair] = entry
        sources[pair] = "computed"
        if cache is not None:
            key, fields = keys[pair]
            cache.put(key, fields, entry)
        data = write()
        bars.pair(pair, entry)

    try:
        verify_pairs(
            system, networks, D, todo, options, backend=backend, workers=workers,
            address=address, on_pair=on_pair, milp_progress=bars.milp if progress else None,
        )  # fmt: skip
    finally:
        bars.close()
    outcomes = [PairOutcome(p, sources[p], entries[p])  # type: ignore[arg-type]
                for p in sorted(entries, key=order.__getitem__)]  # fmt: skip
    used = None if backend == "ray" else 1 if backend == "serial" else workers or default_workers()
    return RunReport(
        certificate=data, outcomes=outcomes, seconds=time.perf_counter() - t0, backend=backend,
        workers=used, cache_dir=None if cache is None else str(cache.root), notes=notes,
    )  # fmt: skip


class _Bars:
    """A tqdm bar over pairs and, optionally, one over MILPs (both on stderr)."""

    def __init__(self, pairs: int, done: int, milps: int, enabled: bool, milp: bool) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from tqdm import tqdm

        self._pairs = tqdm(total=pairs, initial=done, unit="pair", desc="pairs", file=sys.stderr,
                           position=0, dynamic_ncols=True)  # fmt: skip
        self._milps = (
            tqdm(
                total=milps,
                unit="MILP",
                desc="MILPs",
                file=sys.stderr,
                position=1,
                leave=False,
                dynamic_ncols=True,
            )  # fmt: skip
            if milp and milps
            else None
        )

    def milp(self, n: int) -> None:
        """``n`` more MILPs finished."""
        if self.enabled and self._milps is not None:
            self._milps.update(n)

    def pair(self, pair: tuple[int, int], entry: dict) -> None:
        """A pair finished."""
        if self.enabled:
            verdict = "safe" if entry["verified_safe"] else "not verified"
            self._pairs.set_postfix_str(f"last {pair}: {verdict}", refresh=False)
            self._pairs.update(1)

    def close(self) -> None:
        """Close the bars."""
        if self.enabled:
            if self._milps is not None:
                self._milps.close()
            self._pairs.close()


def strip_timings(data: dict) -> dict:
    """A copy of a certificate without the fields that differ between identical runs.

    Removed: ``created``, each pair's ``seconds`` and each step's ``profile`` (timings, node
    counts). Two runs of the same verification (any backend, any worker count) give equal results.

    :param data: a certificate dictionary.
    """
    data = json.loads(json.dumps(data))
    data.pop("created", None)
    for pair in data.get("pairs", []):
        pair.pop("seconds", None)
        for step in pair.get("steps", []):
            step.pop("profile", None)
    return data


verifier_source_hash()  # at import: the hash of the code this process runs
