"""ReBAR-MA as a run: the certificate file kept up to date, resume, the pair cache, progress.

:func:`run_verification` is what ``rebar verify`` calls. Around the scheduler
(:func:`shield.verify.backends.verify_pairs`) it keeps

* **an incremental certificate that never loses work** -- nothing is written before the first
  pair is done; then, every time a pair finishes, the certificate is written atomically
  (:func:`shield.certificate.write_certificate`, ``complete: false`` until the last pair) to
  ``out`` when it holds every pair the file at ``out`` held, else to the partial file
  ``<stem>.partial.json`` beside it (:func:`partial_path`), so ``out`` is only ever replaced by a
  superset; an interrupted run (Ctrl-C or a killed process) loses at most the pairs in flight;
* **one run per file** -- an exclusive ``flock`` on ``<out>.lock`` for the whole run: a second
  run on the same ``out`` fails at once (:class:`~shield.errors.InputError`, field ``out``); a
  certificate at ``out`` of *another* run (other system, policies, directions, options or
  verifier) is refused unless ``force=True``; a re-run of the *same* run keeps the pairs it does
  not recompute; ``out`` may not be one of the policy files; stale temporary files of a killed
  run beside ``out`` are removed;
* **the verifier's identity** -- the certificate's options record ``verifier``
  (:func:`shield.verify.cache.verifier_source_hash`), so resume refuses pairs computed by
  another version of the code;
* **resume** -- ``resume=True`` keeps the pairs already in the certificate file and computes only
  the others, after checking the file is for the same system (content hash), the same policies
  (sha256 per agent), directions, steps and options; a file for anything else is refused
  (:class:`~shield.errors.ResumeError`);
* **the cache** -- :class:`shield.verify.cache.PairCache`: a pair already verified with the same
  inputs by the same verifier is read back instead of computed;
* **progress bars** -- one over pairs and one over MILPs (tqdm, on stderr).
"""

from __future__ import annotations

import fcntl
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from rebar_env.system import MultiAgentSystem
from shield.certificate import Certificate, PairEntry, load_certificate, write_certificate
from shield.errors import InputError, ResumeError
from shield.network import ReLUNetwork
from shield.verify.backends import Backend, ScheduleStats, verify_pairs
from shield.verify.cache import PairCache, hash_fields, key_fields, verifier_source_hash
from shield.verify.inputs import check_directions, check_networks, check_pairs
from shield.verify.options import VerifyOptions

__all__ = ["PairOutcome", "RunReport", "partial_path", "run_verification"]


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
    entry: PairEntry


@dataclass
class RunReport:
    """The result of :func:`run_verification`.

    :param certificate: the certificate as last written.
    :param outcomes: one per pair in the certificate, in system order.
    :param seconds: wall time of the run.
    :param backend: the backend used.
    :param workers: the processes that did the work (``0``: nothing to compute; ``None``: Ray's
        choice).
    :param cache_dir: the cache folder used (``None``: no cache).
    :param notes: things the caller may want to print (a missing file to resume, a damaged
        cache entry...).
    :param path: the file the certificate was written to: ``out``, or the partial file when the
        certificate does not (yet) hold every pair the file at ``out`` held.
    """

    certificate: Certificate
    outcomes: list[PairOutcome]
    seconds: float
    backend: str
    workers: int | None
    cache_dir: str | None = None
    notes: list[str] = field(default_factory=list)
    path: Path | None = None

    def count(self, source: str) -> int:
        """How many pairs came from ``source`` (``computed``/``cached``/``resumed``)."""
        return sum(o.source == source for o in self.outcomes)

    def pairs(self, source: str) -> list[tuple[int, int]]:
        """The pairs that came from ``source``."""
        return [o.agents for o in self.outcomes if o.source == source]


def _check_resumable(template: Certificate, found: Certificate) -> None:
    """Refuse a certificate computed for another system, other policies or other options.

    :raises ResumeError: naming what differs.
    """
    where = f"certificate {found.source}"
    if found.system != template.system:
        raise ResumeError(
            f"{where} is for another system (system_hash {found.system.content_hash()[:12]}..., "
            f"this run {template.system.content_hash()[:12]}...)"
        )
    for old, new in zip(found.policies, template.policies, strict=True):
        if old.sha256 != new.sha256:
            raise ResumeError(
                f"{where} was computed for another policy of agent {old.agent} (sha256 "
                f"{old.sha256[:12]}..., this run {new.sha256[:12]}... from {new.path}); verify "
                "afresh (the cache still reuses the unchanged pairs)"
            )
    if not np.array_equal(found.directions, template.directions):
        raise ResumeError(
            f"{where} used other directions ({len(found.directions)} of them, this run "
            f"{len(template.directions)})"
        )
    old_opt, new_opt = dict(found.options), dict(template.options)
    if old_opt.get("verifier") != new_opt.get("verifier"):
        old_v = old_opt.get("verifier") or "not recorded"
        raise ResumeError(
            f"{where} was computed by another version of the verifier (source hash "
            f"{str(old_v)[:12]}..., this code {str(new_opt.get('verifier'))[:12]}...)"
        )
    for name in sorted(set(old_opt) | set(new_opt)):
        if old_opt.get(name, "<absent>") != new_opt.get(name, "<absent>"):
            raise ResumeError(
                f"{where} used option {name}={old_opt.get(name, '<absent>')!r}, this run "
                f"{new_opt.get(name, '<absent>')!r}"
            )


def _cached_entry(template: Certificate, data: dict, agents: tuple[int, int]) -> PairEntry | None:
    """The cached JSON entry as a pair entry of ``template``'s certificate (``None``: invalid)."""
    try:
        entry = PairEntry.from_dict(data, "pair.", template.system)
        template.with_entries([entry])  # checks the pair against the certificate's system
    except (ValueError, TypeError, KeyError):
        return None
    return entry if entry.agents == agents else None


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
    force: bool = False,
) -> RunReport:
    """ReBAR-MA: verify pairs in parallel and keep the certificate file up to date as they finish.

    Nothing is written before the first pair is done; then the certificate is rewritten
    atomically after every finished pair (and once at the end), with the pairs in system order
    and ``complete: false`` until every pair of the system is in it, to ``out`` if it holds every
    pair the file at ``out`` held, else to :func:`partial_path` (module docstring). An interrupt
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
        same system, policies, directions and options: otherwise :class:`ResumeError`).
    :param backend: see :func:`verify_pairs`.
    :param workers: see :func:`verify_pairs`.
    :param address: Ray cluster address.
    :param cache: reuse and store pairs in this :class:`PairCache` (``None``: no cache).
    :param progress: show tqdm bars (pairs; MILPs for the serial and process backends).
    :param force: start even when ``out`` holds a certificate of another run (or a file that is
        not a certificate); it is replaced once this run's certificate holds its pairs.
    :raises InputError: bad inputs (naming the field); field ``out``: a folder, a policy file,
        a certificate of another run without ``force``, or another run holding the lock.
    :raises ResumeError: a certificate that cannot be resumed.
    """
    t0 = time.perf_counter()
    options = options or VerifyOptions()
    check_networks(system, networks)
    D = check_directions(directions)
    wanted = check_pairs(system, pairs)
    out = Path(out)
    _check_out(out, policy_paths)
    partial = partial_path(out)
    template = options.certificate(system, networks, policy_paths, D, [])
    template = replace(template, options={**template.options, "verifier": verifier_source_hash()})
    with _OutLock(out):
        for stale in (*out.parent.glob(f".{out.name}.*.tmp"),
                      *out.parent.glob(f".{partial.name}.*.tmp")):  # fmt: skip
            stale.unlink(missing_ok=True)  # a killed run's temporary files (we hold the lock)
        return _run_locked(
            system, networks, D, wanted, out, partial, template, options, resume=resume,
            force=force, backend=backend, workers=workers, address=address, cache=cache,
            progress=progress, t0=t0,
        )  # fmt: skip


def partial_path(out: str | os.PathLike) -> Path:
    """The partial file of a run on ``out``: ``<stem>.partial.json`` beside it, where progress
    goes while the certificate does not hold every pair the file at ``out`` holds."""
    out = Path(out)
    return out.with_name(f"{out.stem}.partial.json")


def _check_out(out: Path, policy_paths: Sequence[str | os.PathLike | None]) -> None:
    """``out`` is not a folder and not one of the policy files.

    :raises InputError: field ``out``.
    """
    if out.is_dir():
        raise InputError("out", f"{out} is a folder; name the certificate file")
    if out.exists():
        for a, p in enumerate(policy_paths):
            if p is not None and os.path.exists(p) and os.path.samefile(p, out):
                raise InputError("out", f"{out} is the policy file of agent {a}")


class _OutLock:
    """An exclusive, non-blocking ``flock`` on ``<out>.lock`` (removed on release).

    :raises InputError: field ``out``: another process holds it.
    """

    def __init__(self, out: Path) -> None:
        self.path = out.with_name(f"{out.name}.lock")
        self.fd: int | None = None

    def __enter__(self) -> _OutLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise InputError(
                    "out",
                    f"another rebar verify is writing {self.path.with_suffix('')} (it holds "
                    f"{self.path}); wait for it to end or use another --out",
                ) from None
            try:  # the holder before us may have removed the file after we opened it: retry
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self.fd)
            self.fd = None


def _run_locked(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    D: np.ndarray,
    wanted: list[tuple[int, int]],
    out: Path,
    partial: Path,
    template: Certificate,
    options: VerifyOptions,
    *,
    resume: bool,
    force: bool,
    backend: Backend,
    workers: int | None,
    address: str | None,
    cache: PairCache | None,
    progress: bool,
    t0: float,
) -> RunReport:
    """:func:`run_verification` once ``out``'s lock is held."""
    notes: list[str] = []
    entries: dict[tuple[int, int], PairEntry] = {}
    sources: dict[tuple[int, int], str] = {}
    on_disk: set[tuple[int, int]] = set()  # what ``out`` holds: it is replaced only by a superset
    if out.exists():
        try:
            found: Certificate | None = load_certificate(out)
        except ValueError as err:
            if resume or not force:
                raise InputError(
                    "out", f"{out} exists and is not a certificate ({err}); use --force to "
                    "replace it, or another --out"
                ) from None  # fmt: skip
            found = None
        if found is not None:
            on_disk = set(found.pairs)
            try:
                _check_resumable(template, found)
            except ResumeError as err:
                if resume:
                    raise
                if not force:
                    raise InputError(
                        "out", f"{out} holds a certificate of another run: {err.message}; use "
                        "--force to replace it (it stays until the new run holds its pairs; "
                        f"progress goes to {partial.name} meanwhile) or another --out",
                    ) from None  # fmt: skip
                notes.append(f"force: {out} is of another run; it is replaced once this run "
                             f"holds its {len(on_disk)} pair(s)")  # fmt: skip
            else:  # the same run: keep its pairs (recomputed only if listed and not resuming)
                for e in found.entries:
                    entries[e.agents] = e
                    sources[e.agents] = "resumed"
    elif resume:
        notes.append(f"resume: {out} does not exist yet; starting afresh")
    keys: dict[tuple[int, int], tuple[str, dict]] = {}
    sys_hash = system.content_hash()
    shas = template.policy_hashes
    todo = []
    for i, j in wanted:
        if (i, j) in entries and resume:
            continue
        fields = key_fields(sys_hash, system.n_agents, i, j, shas[i], shas[j], D, options)
        key = hash_fields(fields)
        keys[(i, j)] = (key, fields)
        raw = cache.get(key, (i, j)) if cache is not None else None
        hit = None if raw is None else _cached_entry(template, raw, (i, j))
        if hit is None and cache is not None and cache.path(key).exists():
            notes.append(f"cache: entry {key[:12]}... for pair {(i, j)} is invalid (damaged, "
                         "edited or from another cache: its MAC does not verify); recomputed")
        if hit is not None:
            entries[(i, j)] = hit
            sources[(i, j)] = "cached"
        else:
            todo.append((i, j))
    order = {p: k for k, p in enumerate(system.pairs)}
    written: Path | None = None

    def write() -> Certificate:
        nonlocal written
        cert = template.with_entries(entries.values())
        if on_disk <= set(cert.pairs):
            write_certificate(out, cert)
            partial.unlink(missing_ok=True)
            written = out
        else:
            write_certificate(partial, cert)
            written = partial
        return cert

    data = template.with_entries(entries.values())
    bars = _Bars(len(wanted), len(wanted) - len(todo), len(todo) * options.steps * len(D),
                 enabled=progress, milp=backend != "ray")  # fmt: skip

    def on_pair(pair: tuple[int, int], entry: PairEntry) -> None:
        nonlocal data
        entries[pair] = entry
        sources[pair] = "computed"
        if cache is not None:
            key, fields = keys[pair]
            cache.put(key, fields, entry)
        data = write()
        bars.pair(pair, entry)

    stats = ScheduleStats()
    try:
        verify_pairs(
            system, networks, D, todo, options, backend=backend, workers=workers,
            address=address, on_pair=on_pair, milp_progress=bars.milp if progress else None,
            stats=stats,
        )  # fmt: skip
    finally:
        bars.close()
    data = write()  # the cached and kept pairs, when nothing was computed
    if written == partial:
        notes.append(f"{out} holds pairs this run did not verify: the certificate is in "
                     f"{partial}; {out} is unchanged")  # fmt: skip
    outcomes = [PairOutcome(p, sources[p], entries[p])  # type: ignore[arg-type]
                for p in sorted(entries, key=order.__getitem__)]  # fmt: skip
    used = None if backend == "ray" else stats.processes
    return RunReport(
        certificate=data, outcomes=outcomes, seconds=time.perf_counter() - t0, backend=backend,
        workers=used, cache_dir=None if cache is None else str(cache.root), notes=notes,
        path=written,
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

    def pair(self, pair: tuple[int, int], entry: PairEntry) -> None:
        """A pair finished."""
        if self.enabled:
            verdict = "safe" if entry.verified_safe else "not verified"
            self._pairs.set_postfix_str(f"last {pair}: {verdict}", refresh=False)
            self._pairs.update(1)

    def close(self) -> None:
        """Close the bars."""
        if self.enabled:
            if self._milps is not None:
                self._milps.close()
            self._pairs.close()
