"""ReBAR-MA as a run: the certificate file kept up to date, resume, the pair cache, progress.

:func:`run_verification` is what ``rebar verify`` calls. Around the scheduler
(:func:`shield.verify.backends.verify_pairs`) it keeps

* **an incremental certificate** -- the certificate file is rewritten atomically
  (:func:`shield.certificate.write_certificate`, ``complete: false`` until the last pair) every
  time a pair finishes, so an interrupted run (Ctrl-C or a killed process) loses at most the
  pairs in flight;
* **resume** -- ``resume=True`` keeps the pairs already in the certificate file and computes only
  the others, after checking the file is for the same system (content hash), the same policies
  (sha256 per agent), directions, steps and options; a file for anything else is refused
  (:class:`~shield.errors.ResumeError`);
* **the cache** -- :class:`shield.verify.cache.PairCache`: a pair already verified with the same
  inputs by the same verifier is read back instead of computed;
* **progress bars** -- one over pairs and one over MILPs (tqdm, on stderr).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from rebar_env.system import MultiAgentSystem
from shield.certificate import Certificate, PairEntry, load_certificate, write_certificate
from shield.errors import ResumeError
from shield.network import ReLUNetwork
from shield.verify.backends import Backend, ScheduleStats, verify_pairs
from shield.verify.cache import PairCache, hash_fields, key_fields
from shield.verify.inputs import check_directions, check_networks, check_pairs
from shield.verify.options import VerifyOptions

__all__ = ["PairOutcome", "RunReport", "run_verification"]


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
    """

    certificate: Certificate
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
        same system, policies, directions and options: otherwise :class:`ResumeError`).
    :param backend: see :func:`verify_pairs`.
    :param workers: see :func:`verify_pairs`.
    :param address: Ray cluster address.
    :param cache: reuse and store pairs in this :class:`PairCache` (``None``: no cache).
    :param progress: show tqdm bars (pairs; MILPs for the serial and process backends).
    :raises InputError: bad inputs (naming the field).
    :raises ResumeError: a certificate that cannot be resumed.
    """
    t0 = time.perf_counter()
    options = options or VerifyOptions()
    check_networks(system, networks)
    D = check_directions(directions)
    wanted = check_pairs(system, pairs)
    out = Path(out)
    template = options.certificate(system, networks, policy_paths, D, [])
    notes: list[str] = []
    entries: dict[tuple[int, int], PairEntry] = {}
    sources: dict[tuple[int, int], str] = {}
    if resume:
        if out.exists():
            found = load_certificate(out)
            _check_resumable(template, found)
            for e in found.entries:
                entries[e.agents] = e
                sources[e.agents] = "resumed"
        else:
            notes.append(f"resume: {out} does not exist yet; starting afresh")
    keys: dict[tuple[int, int], tuple[str, dict]] = {}
    sys_hash = system.content_hash()
    shas = template.policy_hashes
    todo = []
    for i, j in wanted:
        if (i, j) in entries:
            continue
        fields = key_fields(sys_hash, system.n_agents, i, j, shas[i], shas[j], D, options)
        key = hash_fields(fields)
        keys[(i, j)] = (key, fields)
        raw = cache.get(key, (i, j)) if cache is not None else None
        hit = None if raw is None else _cached_entry(template, raw, (i, j))
        if raw is not None and hit is None:
            notes.append(f"cache: entry {key[:12]}... for pair {(i, j)} is invalid; recomputed")
        if hit is not None:
            entries[(i, j)] = hit
            sources[(i, j)] = "cached"
        else:
            todo.append((i, j))
    order = {p: k for k, p in enumerate(system.pairs)}

    def write() -> Certificate:
        cert = template.with_entries(entries.values())
        write_certificate(out, cert)
        return cert

    data = write()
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
    outcomes = [PairOutcome(p, sources[p], entries[p])  # type: ignore[arg-type]
                for p in sorted(entries, key=order.__getitem__)]  # fmt: skip
    used = None if backend == "ray" else stats.processes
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
