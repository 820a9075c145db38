"""One scheduler for the verifier's jobs: every worker busy until the last MILP.

A pair's verification is a *pair job*: a generator (:func:`shield.verify.rebar.pair_job`) that
runs its light steps here and yields its heavy ones, each either

* a :class:`Call` -- a function to run anywhere (the neuron bounds of a step: interval bounds and
  the LPs of the bound tightening; a whole step of the cell verifier), whose result is sent back
  into the generator;
* a :class:`Calls` -- calls that may run at the same time (``method="leaves"``: a step's
  directions in one part per worker), whose results are sent back as a list; or
* a :class:`~shield.verify.search.StepSearch` -- the directions of one step, whose MILPs are
  jobs of their own.

:func:`drive_here` runs a pair job in this process. :func:`run_pair_jobs` runs many on ``workers``
``spawn``-ed processes: whenever a worker is free it takes the next job of the pairs in flight
(oldest pair first, so pairs finish, and reach the certificate file, in order), and starts the
next pair when none of them has a job ready. A single pair thus uses every worker (its 40
directions are 40 jobs), and many pairs keep every worker busy to the end instead of leaving the
last pair to one process. Each worker keeps the model of the steps it has solved for (a step's
model is sent once per worker) and its own ``Highs`` (HiGHS's thread scheduler is global to a
process: ``threads`` is never changed). Every MILP starts from the best point any worker has found
for its step (:class:`~shield.verify.search.StepSearch`).

Workers ignore SIGINT (the parent decides, and terminates them) and die with their parent (the
kernel's ``PR_SET_PDEATHSIG`` on Linux, a ``getppid`` poll between jobs everywhere). A worker that
dies (killed, out of memory) is replaced and its job is given to another worker; a job that kills
two workers stops the run (:class:`~shield.errors.WorkerError` naming the pair). Offsets are dual
bounds whichever process solved them; only timings and node counts differ between runs.
"""

from __future__ import annotations

import collections
import multiprocessing
import os
import pickle
import queue
import signal
import sys
import traceback
from collections.abc import Callable, Generator, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

from shield.errors import WorkerError
from shield.verify.cache import verifier_source_hash
from shield.verify.search import StepSearch

__all__ = ["Call", "Calls", "PairJob", "ScheduleStats", "drive_here", "run_pair_jobs"]

_POLL_SECONDS = 0.2
_MAX_TRIES = 2
"""A job is given to at most this many workers: one that kills two workers stops the run."""


@dataclass(frozen=True)
class Call:
    """A job that runs ``fn(*args)`` (a module-level function, picklable arguments).

    :param progress: where the call's share of a progress bar goes (``ticks`` units in all):
        run in this process, ``fn`` gets it as its ``progress`` keyword and reports as it goes
        (the rest is reported at its end); run on a worker, all ``ticks`` at its end.
    """

    fn: Callable[..., Any]
    args: tuple[Any, ...]
    progress: Callable[[int], Any] | None = field(default=None, compare=False)
    ticks: int = 0


@dataclass(frozen=True)
class Calls:
    """Independent calls of one pair job: each is a job of its own (workers run them side by
    side); the pair gets their results as a list, in order, when the last one is done."""

    calls: tuple[Call, ...]


def _call_here(call: Call) -> Any:
    """Run ``call`` in this process, its progress reported as it goes."""
    if call.progress is None:
        return call.fn(*call.args)
    sent = 0

    def tick(n: int) -> None:
        nonlocal sent
        n = min(int(n), call.ticks - sent)
        if n > 0 and call.progress is not None:
            sent += n
            call.progress(n)

    value = call.fn(*call.args, progress=tick)
    tick(call.ticks - sent)
    return value


PairJob = Generator["Call | Calls | StepSearch", Any, Any]
"""A pair's verification: yields :class:`Call`, :class:`Calls` and :class:`StepSearch` jobs,
returns its result. A :class:`Call`'s result is sent back into it, a :class:`Calls`' list of
results; after a :class:`StepSearch`, ``None`` (its outcomes are in the search)."""


@dataclass
class ScheduleStats:
    """What a run of :func:`run_pair_jobs` did (filled in as it runs).

    :param pids: the worker processes that finished at least one job.
    :param jobs: jobs finished by workers (MILPs and calls; not the calls run in the parent
        while no worker had started up).
    :param retried: jobs given to another worker after theirs died.
    """

    pids: set[int] = field(default_factory=set)
    jobs: int = 0
    retried: int = 0

    @property
    def processes(self) -> int:
        """How many processes did the work."""
        return len(self.pids)


def drive_here(job: PairJob) -> Any:
    """Run a pair job to its end in this process; its result."""
    value: Any = None
    try:
        while True:
            request = job.send(value)
            if isinstance(request, Call):
                value = _call_here(request)
            elif isinstance(request, Calls):
                value = [_call_here(call) for call in request.calls]
            else:
                request.run_here()
                value = None
    except StopIteration as stop:
        return stop.value


# -- the worker -----------------------------------------------------------------------------------


def _die_with_parent() -> None:
    """On Linux, ask the kernel to SIGKILL this process when its parent dies
    (``prctl(PR_SET_PDEATHSIG)``): a worker in the middle of a long MILP would otherwise run it to
    the end. Elsewhere (and as a second line) the worker polls ``getppid`` between jobs. The
    workers are started from the parent's main thread, whose end is the process's."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # no libc prctl: the getppid poll remains
        pass


def _worker_main(inbox: Any, results: Any, source_hash: str) -> None:
    """A worker: jobs from ``inbox`` until ``None``; messages to ``results``.

    Jobs: ``("call", id, fn, args)``, ``("milp", id, key, spec | None, c, start)`` (a spec the
    first time this worker sees the step ``key``) and ``("drop", key)``. Messages:
    ``("ready", None, pid, None)`` once its imports are done, ``("done", id, pid, result)`` and
    ``("error", id, pid, exception, traceback)`` (``id`` ``None``: it refused its sources).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    pid, parent = os.getpid(), os.getppid()
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before the line above
        return
    if source_hash and source_hash != verifier_source_hash():
        err = WorkerError(
            f"this worker (pid {pid}) imported another version of the verifier than the "
            "process that started the run (were shield/ or rebar_env/ sources edited during the "
            "run?); restart the run (resuming it keeps the finished pairs)"
        )
        results.put(("error", None, pid, err, ""))
        return
    results.put(("ready", None, pid, None))
    solvers: dict[Hashable, Any] = {}
    while True:
        try:
            msg = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:  # the parent was killed: nobody will read the result
                return
            continue
        if msg is None:
            return
        if msg[0] == "drop":
            solvers.pop(msg[1], None)
            continue
        job_id = msg[1]
        try:
            if msg[0] == "call":
                result = msg[2](*msg[3])
            else:
                _, _, key, spec, c, start = msg
                if spec is not None:
                    solvers[key] = spec.solver()
                solver = solvers[key]
                if start is not None:
                    solver.add_start(start)
                result = solver.solve(c)
        except Exception as err:  # sent to the parent, which re-raises it
            tb = traceback.format_exc()
            try:
                pickle.dumps(err)
            except Exception:
                err = RuntimeError(f"{type(err).__name__}: {err}")
            results.put(("error", job_id, pid, err, tb))
            return
        results.put(("done", job_id, pid, result))


# -- the parent -----------------------------------------------------------------------------------


@dataclass
class _Pair:
    """A pair job in flight."""

    key: Hashable
    job: PairJob
    request: Call | Calls | StepSearch | None = None
    step: int = -1  # which request this is (a step's model key is (pair key, step))
    call_sent: bool = False
    parts_sent: int = 0  # a Calls request: calls handed out, and the results back
    parts: dict[int, Any] = field(default_factory=dict)


@dataclass
class _Job:
    """A job sent to a worker (kept to give it to another worker if that one dies)."""

    pair: _Pair
    step: int
    k: int | None  # the direction (None: a call)
    payload: tuple[Any, ...]  # call: (fn, args); MILP: (spec, c, start)
    tries: int = 0
    part: int | None = None  # which call of a Calls request


def _what(job: _Job) -> str:
    """What a job computes, for error messages."""
    if job.part is not None:
        return f"part {job.part} of its directions"
    return "its bounds" if job.k is None else f"direction {job.k}"


class _Worker:
    def __init__(self, mp: Any, results: Any, source_hash: str, n: int) -> None:
        self.inbox = mp.Queue()
        self.proc = mp.Process(target=_worker_main, args=(self.inbox, results, source_hash),
                               name=f"rebar-verify-worker-{n}", daemon=True)  # fmt: skip
        self.proc.start()
        self.ready = False
        self.job: int | None = None
        self.steps: set[Hashable] = set()

    def close(self, terminate: bool) -> None:
        if terminate and self.proc.is_alive():
            self.proc.terminate()
        elif self.proc.is_alive():
            self.inbox.put(None)
        self.proc.join(timeout=5)
        self.inbox.cancel_join_thread()
        self.inbox.close()


class _Scheduler:
    def __init__(
        self, pairs: Iterable[tuple[Hashable, Callable[[], PairJob]]], workers: int,
        on_done: Callable[[Hashable, Any], Any], source_hash: str, stats: ScheduleStats,
        start_here: bool,
    ) -> None:  # fmt: skip
        self.start_here = start_here
        self.waiting = collections.deque(pairs)
        self.active: list[_Pair] = []
        self.on_done, self.stats, self.source_hash = on_done, stats, source_hash
        self.mp = multiprocessing.get_context("spawn")
        self.results = self.mp.Queue()
        self.workers: list[_Worker] = []
        self.spawned = 0
        for _ in range(workers):
            self._spawn()
        self.jobs: dict[int, _Job] = {}
        self.retry: collections.deque[int] = collections.deque()
        self.next_id = 0

    def _spawn(self) -> _Worker:
        w = _Worker(self.mp, self.results, self.source_hash, self.spawned)
        self.spawned += 1
        self.workers.append(w)
        return w

    # the pairs' generators

    def _advance(self, pair: _Pair, value: Any) -> None:
        """Run ``pair``'s generator here to its next job (or its end)."""
        while True:
            try:
                request = pair.job.send(value)
            except StopIteration as stop:
                self.active.remove(pair)
                self._drop((pair.key, pair.step))
                self.on_done(pair.key, stop.value)
                return
            self._drop((pair.key, pair.step))
            pair.request, pair.step, pair.call_sent = request, pair.step + 1, False
            pair.parts_sent, pair.parts = 0, {}
            if isinstance(request, StepSearch) and request.done:
                value = None
                continue
            return

    def _drop(self, step_key: Hashable) -> None:
        for w in self.workers:
            if step_key in w.steps:
                w.steps.discard(step_key)
                w.inbox.put(("drop", step_key))

    def _take(self) -> int | None:
        """The next job to send: a retried one, else the oldest pair's, else a new pair's."""
        if self.retry:
            return self.retry.popleft()
        while True:
            for pair in list(self.active):
                req = pair.request
                if isinstance(req, Call):
                    if not pair.call_sent:
                        pair.call_sent = True
                        return self._new_job(pair, None, (req.fn, req.args))
                    continue
                if isinstance(req, Calls):
                    if pair.parts_sent < len(req.calls):
                        call = req.calls[pair.parts_sent]
                        pair.parts_sent += 1
                        return self._new_job(pair, None, (call.fn, call.args),
                                             part=pair.parts_sent - 1)  # fmt: skip
                    continue
                assert isinstance(req, StepSearch)
                nxt = req.next_job()
                if nxt is not None:
                    k, start = nxt
                    return self._new_job(pair, k, (req.spec, req.D[k], start))
                if req.done:  # the last directions were implied
                    self._advance(pair, None)
                    return self._take()
            if not self.waiting:
                return None
            key, make = self.waiting.popleft()
            pair = _Pair(key, make())
            self.active.append(pair)
            self._advance(pair, None)

    def _new_job(
        self, pair: _Pair, k: int | None, payload: tuple[Any, ...], part: int | None = None
    ) -> int:
        job_id = self.next_id
        self.jobs[job_id] = _Job(pair, pair.step, k, payload, part=part)
        self.next_id += 1
        return job_id

    def _send(self, w: _Worker, job_id: int) -> None:
        job = self.jobs[job_id]
        job.tries += 1
        w.job = job_id
        if job.k is None:
            fn, args = job.payload
            w.inbox.put(("call", job_id, fn, args))
            return
        spec, c, start = job.payload
        step_key = (job.pair.key, job.step)
        first = step_key not in w.steps
        w.steps.add(step_key)
        w.inbox.put(("milp", job_id, step_key, spec if first else None, c, start))

    def _dispatch(self) -> None:
        """Give every idle worker a job. While no worker has started up yet (imports take about
        a second), a call (a step's bounds) runs here instead: the first MILPs need it."""
        idle = [w for w in self.workers if w.job is None]
        while idle:
            job_id = self._take()
            if job_id is None:
                return
            job = self.jobs[job_id]
            here = job.k is None and isinstance(job.pair.request, Call)  # not a part of Calls
            if self.start_here and here and not any(w.ready for w in self.workers):
                call = job.pair.request
                assert isinstance(call, Call)
                self._finish(job_id, None, _call_here(call), reported=True)
                continue
            self._send(idle.pop(0), job_id)

    def _finish(self, job_id: int, pid: int | None, result: Any, reported: bool = False) -> None:
        job = self.jobs.pop(job_id, None)
        if job is None:  # a late answer of a worker that died after sending it: retried already
            return
        for w in self.workers:
            if w.job == job_id:
                w.job = None
        if pid is not None:
            self.stats.pids.add(pid)
            self.stats.jobs += 1
        pair = job.pair
        if job.part is not None:
            calls = pair.request
            assert isinstance(calls, Calls) and job.step == pair.step
            part = calls.calls[job.part]
            if part.progress is not None:
                part.progress(part.ticks)
            pair.parts[job.part] = result
            if len(pair.parts) == len(calls.calls):
                self._advance(pair, [pair.parts[n] for n in range(len(calls.calls))])
            return
        if job.k is None:
            call = pair.request
            if not reported and isinstance(call, Call) and call.progress is not None:
                call.progress(call.ticks)
            self._advance(pair, result)
            return
        search = pair.request
        assert isinstance(search, StepSearch) and job.step == pair.step
        search.deliver(job.k, result)
        if search.done:
            self._advance(pair, None)

    def _replace_dead(self) -> None:
        for w in list(self.workers):
            if w.proc.is_alive() or w.proc.exitcode is None:
                continue
            self.workers.remove(w)
            w.close(terminate=True)
            if w.job is not None:
                job = self.jobs[w.job]
                if job.tries >= _MAX_TRIES:
                    what = _what(job)
                    raise WorkerError(
                        f"pair {job.pair.key}, step {job.step}: {what} killed {job.tries} worker "
                        f"processes (last exit code {w.proc.exitcode}); the finished pairs are "
                        "kept (resume the run to compute the rest)"
                    )
                self.retry.append(w.job)
                self.stats.retried += 1
            self._spawn()

    def run(self) -> None:
        try:
            self._dispatch()
            while self.jobs or self.active or self.waiting:
                try:
                    msg = self.results.get(timeout=_POLL_SECONDS)
                except queue.Empty:
                    self._replace_dead()
                    self._dispatch()
                    continue
                if msg[0] == "ready":
                    for w in self.workers:
                        if w.proc.pid == msg[2]:
                            w.ready = True
                    continue
                if msg[0] == "error":
                    _, job_id, pid, err, tb = msg
                    if job_id is None:
                        raise err
                    job = self.jobs[job_id]
                    what = _what(job)
                    err.add_note(f"while computing {what} of pair {job.pair.key}, step "
                                 f"{job.step}, in worker {pid}:\n{tb}")  # fmt: skip
                    raise err
                self._finish(msg[1], msg[2], msg[3])
                self._dispatch()
        finally:
            busy = bool(self.jobs or self.active or self.waiting)
            for w in self.workers:
                w.close(terminate=busy)
            self.results.cancel_join_thread()
            self.results.close()


def run_pair_jobs(
    pairs: Iterable[tuple[Hashable, Callable[[], PairJob]]],
    workers: int,
    on_done: Callable[[Hashable, Any], Any],
    *,
    source_hash: str | None = None,
    stats: ScheduleStats | None = None,
    start_here: bool = True,
) -> ScheduleStats:
    """Run pair jobs on ``workers`` ``spawn``-ed processes (module docstring).

    :param pairs: ``(key, make)`` per pair, ``make()`` returning its :data:`PairJob` (started
        only when a worker is free for it).
    :param workers: worker processes (at least 1).
    :param on_done: called here with ``(key, result)`` as each pair finishes.
    :param source_hash: the verifier's sources (:func:`verifier_source_hash`, the default): a
        worker that imported others refuses to work (``""``: no check).
    :param stats: filled in as the run goes (default: a new one).
    :param start_here: while no worker has started up (about a second of imports), run calls
        (a step's bounds) in this process; ``False``: every job runs on a worker.
    :return: the :class:`ScheduleStats`.
    :raises WorkerError: a job killed two workers, or a worker refused its sources; an exception
        raised by a job is re-raised here with a note naming the pair, step and direction.
    """
    stats = ScheduleStats() if stats is None else stats
    hash_ = verifier_source_hash() if source_hash is None else source_hash
    _Scheduler(pairs, max(1, int(workers)), on_done, hash_, stats, start_here).run()
    return stats
