"""Where pairs run: in this process, on a ``spawn`` process pool, or on a Ray cluster.

The paper's Algorithm 2 splits an N-agent system into its ``N (N - 1) / 2`` pair sub-problems,
each solved by :func:`shield.verify.rebar.verify_pair` (a pure function), "in parallel".
:func:`verify_pairs` is that loop, with three backends:

* ``"serial"`` -- in this process;
* ``"process"`` -- a pool of ``spawn``-ed worker processes, one HiGHS model at a time per process
  (HiGHS's thread scheduler is process-global and neither HiGHS nor torch survive ``fork``
  well). Workers ignore SIGINT (the parent decides and terminates them) and stop before their
  next pair when their parent has died;
* ``"ray"`` -- the same pair task on a Ray cluster, local or ``address=...``.

The result is the same whichever backend runs it: pairs are returned in
:attr:`~rebar_env.system.MultiAgentSystem.pairs` order whatever order they finish in, and only
the timing fields differ between runs (:func:`shield.certificate.strip_timings`).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import queue
import signal
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.system import MultiAgentSystem
from shield.certificate import PairEntry
from shield.errors import InputError
from shield.network import ReLUNetwork
from shield.verify.cache import verifier_source_hash
from shield.verify.inputs import check_directions, check_networks, check_pairs, check_whole
from shield.verify.options import VerifyOptions
from shield.verify.rebar import verify_pair

__all__ = ["BACKENDS", "Backend", "default_workers", "verify_pairs"]

Backend = Literal["serial", "process", "ray"]
BACKENDS: tuple[str, ...] = ("serial", "process", "ray")
"""The pair schedulers: in this process, a ``spawn`` process pool, a Ray cluster."""

_POLL_SECONDS = 0.2


@dataclass(frozen=True)
class _Context:
    """What every pair task needs; pickled once per worker process (or put once into Ray)."""

    system: MultiAgentSystem
    networks: tuple[ReLUNetwork, ...]
    directions: NDArray[np.float64]
    options: VerifyOptions
    source_hash: str = ""


def _solve(
    ctx: _Context, i: int, j: int, progress: Callable[[int], Any] | None
) -> PairEntry:
    if ctx.source_hash and ctx.source_hash != verifier_source_hash():
        raise RuntimeError(
            f"pair ({i}, {j}): this worker (pid {os.getpid()}) imported another version of the "
            "verifier than the process that started the run (were shield/ or rebar_env/ sources "
            "edited during the run?); restart the run (resuming it keeps the finished pairs)"
        )
    res = verify_pair(
        ctx.system, ctx.networks, i, j, ctx.directions, progress=progress,
        **ctx.options.verify_kwargs(),
    )  # fmt: skip
    return res.entry()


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


def _ray_task(ctx: _Context, i: int, j: int) -> PairEntry:
    """The Ray pair task (same work as a pool worker's)."""
    return _solve(ctx, i, j, None)


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


OnDone = Callable[[tuple[int, int], PairEntry], Any]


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
                    "finished pairs are kept (resume the run to compute the rest)"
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
        raise InputError(
            "backend", "'ray' needs ray, which is not installed (pip install 'rebar-env[ray]')"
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


# -- the scheduler --------------------------------------------------------------------------------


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
) -> dict[tuple[int, int], PairEntry]:
    """Verify ``pairs`` (default: all) with ``backend``; the certificate's pair entries.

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
    check_networks(system, networks)
    D = check_directions(directions)
    todo = check_pairs(system, pairs)
    if backend not in BACKENDS:
        raise InputError("backend", f"unknown {backend!r}; known: {', '.join(BACKENDS)}")
    if workers is not None:
        workers = check_whole("workers", workers)
    ctx = _Context(system, tuple(networks), D, options, verifier_source_hash())
    out: dict[tuple[int, int], PairEntry] = {}

    def done(pair: tuple[int, int], entry: PairEntry) -> None:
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
