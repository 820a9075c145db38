"""Certificates: the one contract between the offline verifier and the runtime shield.

The verifier (:mod:`shield.verify`) writes a certificate; the shield (:mod:`shield.runtime`)
reads one; neither imports the other. A certificate is a plain, versioned JSON file, typed here
once (:class:`Certificate`, :class:`PairEntry`, :class:`StepEntry`, :class:`StepProfile`,
:class:`PolicyRecord`) with ``to_dict``/``from_dict``; loading validates it and names the first
bad field. Four files: :mod:`~shield.certificate.rbpoa` (what the numbers mean: polygons,
margins, statuses), :mod:`~shield.certificate.schema` (the JSON checks),
:mod:`~shield.certificate.entries` (the typed parts) and :mod:`~shield.certificate.file` (the
whole, and how it is built, written, read and used).

Layout (``format: "rebar-certificate"``, ``version: 1``)::

    {
      "format": "rebar-certificate", "version": 1, "created": "...",
      "system": {...MultiAgentSystem.to_dict()...}, "system_hash": "<sha256>",
      "measurement": "shared" | "independent",
      "policies": [{"agent": 0, "path": "A.npz", "sha256": "..."}, ...],
      "directions": [[cx, cy], ...],
      "options": {"steps": 1, "next_state_in_domain": false, "time_limit": null,
                  "margin": "offset = mip_dual_bound - 1e-6 * (1 + |mip_dual_bound|)", ...},
      "pairs": [{"agents": [i, j],
                 "steps": [{"directions": [...], "offsets": [...], "empty": false,
                            "status": ["optimal", ...], "verified_safe": true,
                            "profile": {...timings and node counts...}}, ...],
                 "seconds": 12.3, "verified_safe": true}, ...],
      "complete": true,
      "verified_safe": true
    }

The RBPOA of a pair at a step is ``{Δ = p_j - p_i : directions[k] . Δ >= offsets[k]}``
(:func:`polygon_from_offsets`). ``offsets[k]`` is ``null`` when there is no bound in that
direction (the set is unbounded there and the step is not verified safe), and every offset is
``null`` when ``empty`` is true (the backprojection set is empty: the pair cannot reach the target
in one step). ``verified_safe`` of the system is true only when the pair list is complete and
every pair is verified safe (its one-step RBPOA inside the collision set). Each offset is a sound
bound lowered by the certificate's ``margin`` rule (:data:`MARGIN_RULE`, :data:`CELL_MARGIN_RULE`,
:func:`offset_margin`).

**Policy paths.** A relative ``path`` is relative to the certificate's own folder: writing a
certificate (:func:`write_certificate`) rewrites relative paths for the folder it is written to,
and :func:`load_policies` resolves them against the folder it was read from, so a folder holding a
certificate and its policies can be moved as a whole. Absolute paths stay as they are.

:func:`write_certificate` writes atomically (temp file + rename), so a reader never sees half a
file; a certificate may hold some of the pairs only (``complete: false``), so that a long run can
rewrite the file as pairs finish.
"""

from shield.certificate.entries import PairEntry, PairSets, PolicyRecord, StepEntry, StepProfile
from shield.certificate.file import (
    FORMAT,
    VERSION,
    Certificate,
    build_certificate,
    check_policies,
    load_certificate,
    load_policies,
    open_certificate,
    require_system,
    strip_timings,
    write_certificate,
)
from shield.certificate.rbpoa import (
    CELL_MARGIN_RULE,
    MARGIN_REL,
    MARGIN_RULE,
    STATUS_CELL_BOUND,
    STATUS_IMPLIED,
    STATUS_INFEASIBLE,
    STATUS_OPTIMAL,
    STATUS_TIME_LIMIT,
    STATUSES,
    offset_margin,
    polygon_from_offsets,
    step_verified_safe,
)
from shield.certificate.witness import Witness, audit_witnesses, falsify_empty, is_member

__all__ = [
    "CELL_MARGIN_RULE",
    "FORMAT",
    "MARGIN_REL",
    "MARGIN_RULE",
    "STATUSES",
    "STATUS_CELL_BOUND",
    "STATUS_IMPLIED",
    "STATUS_INFEASIBLE",
    "STATUS_OPTIMAL",
    "STATUS_TIME_LIMIT",
    "VERSION",
    "Certificate",
    "Witness",
    "audit_witnesses",
    "falsify_empty",
    "is_member",
    "PairEntry",
    "PairSets",
    "PolicyRecord",
    "StepEntry",
    "StepProfile",
    "build_certificate",
    "check_policies",
    "load_certificate",
    "load_policies",
    "offset_margin",
    "open_certificate",
    "polygon_from_offsets",
    "require_system",
    "step_verified_safe",
    "strip_timings",
    "write_certificate",
]
