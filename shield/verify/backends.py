"""Where pairs run: in this process, on a ``spawn`` process pool, or on a Ray cluster.

The paper's Algorithm 2 splits an N-agent system into its ``N (N - 1) / 2`` pair sub-problems,
each solved by :func:`shield.verify.rebar.verify_pair` (a pure function), "in parallel".
:func:`verify_pairs` is that loop, with three backends:

* ``"serial"`` -- in this process;
* ``"process"`` -- ``spawn``-ed worker processes fed by :mod:`shield.verify.scheduler`, one job
  at a time: the bounds of a step or the MILP of one direction, of whichever pair in flight has
  one ready, so a single pair uses every worker and many pairs keep every worker busy to the
  end (HiGHS's thread scheduler is process-global and neither HiGHS nor torch survive ``fork``
  well). Workers ignore SIGINT (the parent decides and terminates them) and exit when their
  parent has died; a dead worker's job is given to another;
* ``"ray"`` -- one task per pair (the pair in one process) on a Ray cluster, local or
  ``address=...``.

Pairs are returned in :attr:`~rebar_env.system.MultiAgentSystem.pairs` order whatever order they
finish in. In one process (``"serial"``, and each Ray task) a run gives the same certificate bits
every time, timings aside (:func:`shield.certificate.strip_timings`); on several worker processes
the MILPs start from points other workers found, so the offsets (sound dual bounds either way)
agree to :data:`shield.verify.search.IMPLIED_TOL` and the witnesses may differ.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import partial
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
from shield.verify.rebar import pair_job, verify_pair
from shield.verify.scheduler import PairJob, ScheduleStats, drive_here, run_pair_jobs

__all__ = ["BACKENDS", "Backend", "ScheduleStats", "default_workers", "verify_pairs"]

Backend = Literal["serial", "process", "ray"]
BACKENDS: tuple[str, ...] = ("serial", "process", "ray")
"""The pair schedulers: in this process, a ``spawn`` process pool, a Ray cluster."""


@dataclass(frozen=True)
class _Context:
    """What every pair task needs; pickled once per worker process (or put once into Ray)."""

    system: MultiAgentSystem
    networks: tuple[ReLUNetwork, ...]
    directions: NDArray[np.float64]
    options: VerifyOptions
    source_hash: str = ""
    workers: int = 1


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


def _pair_job(ctx: _Context, i: int, j: int, progress: Callable[[int], Any] | None) -> PairJob:
    return pair_job(ctx.system, ctx.networks, i, j, ctx.directions, progress=progress,
                    seeds=ctx.workers, **ctx.options.verify_kwargs())  # fmt: skip


def _run_serial(ctx: _Context, todo: list, on_done: OnDone, on_milp: Callable | None) -> None:
    for i, j in todo:
        on_done((i, j), drive_here(_pair_job(ctx, i, j, on_milp)).entry())


def _run_processes(
    ctx: _Context, todo: list, workers: int, on_done: OnDone, on_milp: Callable | None,
    stats: ScheduleStats,
) -> None:  # fmt: skip
    jobs = [(pair, partial(_pair_job, ctx, *pair, on_milp)) for pair in todo]
    run_pair_jobs(jobs, workers, lambda pair, res: on_done(pair, res.entry()),
                  source_hash=ctx.source_hash, stats=stats)  # fmt: skip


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
    stats: ScheduleStats | None = None,
) -> dict[tuple[int, int], PairEntry]:
    """Verify ``pairs`` (default: all) with ``backend``; the certificate's pair entries.

    :param system: the system description.
    :param networks: one policy per agent, in agent order.
    :param directions: ``(K, 2)`` directions.
    :param pairs: the pairs to verify (``i < j``), any order.
    :param options: :class:`VerifyOptions` (default: the defaults).
    :param backend: ``"serial"``, ``"process"`` (``spawn``-ed workers fed one job at a time, see
        the module docstring; with one worker, the work runs in this process instead) or
        ``"ray"``.
    :param workers: processes (default: all cores); with Ray, the CPUs of a cluster started here
        (ignored with ``address``).
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); default: use the
        running Ray, else start a local one.
    :param on_pair: called in this process with ``((i, j), entry)`` as each pair finishes.
    :param milp_progress: called with the number of MILPs finished (serial and process backends).
    :param stats: filled in with the processes that did the work (serial and process backends):
        :class:`~shield.verify.scheduler.ScheduleStats`.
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
    n = 1 if backend == "serial" else default_workers() if workers is None else int(workers)
    ctx = _Context(system, tuple(networks), D, options, verifier_source_hash(), n)
    stats = ScheduleStats() if stats is None else stats
    out: dict[tuple[int, int], PairEntry] = {}

    def done(pair: tuple[int, int], entry: PairEntry) -> None:
        out[pair] = entry
        if on_pair is not None:
            on_pair(pair, entry)

    if not todo:
        pass
    elif backend == "ray":
        _run_ray(ctx, todo, workers, address, done)
    elif n == 1:
        _run_serial(ctx, todo, done, milp_progress)
        stats.pids.add(os.getpid())
    else:
        _run_processes(ctx, todo, n, done, milp_progress, stats)
    return {p: out[p] for p in todo if p in out}
