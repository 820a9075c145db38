"""The proof side of rebar-env: the offline verifier and the runtime shield, joined by certificates.

Two rooms and the contract between them:

* :mod:`shield.verify` -- offline: the pair MILP and its bounds, the cell bound, ReBAR /
  ReBAR-MA (:func:`verify_pair`, :func:`run_verification`: every pair in parallel, resume, cache);
* :mod:`shield.runtime` -- online: the certificate check (:class:`OnlineChecker`) and the
  PettingZoo wrapper that flags or overrides actions (:class:`ShieldWrapper`);
* :mod:`shield.certificate` -- the typed, versioned file one writes and the other reads.

Shared by both: :mod:`shield.relu` (the ReLU network), :mod:`shield.network` (policy files,
``.npz`` or ``.onnx`` through :mod:`shield.onnx`), :mod:`shield.highs` (a silent HiGHS),
:mod:`shield.errors` and :mod:`shield.plot` (figures). The names below are imported on first use,
so ``import shield`` is cheap and importing one room does not load the other.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Certificate": "shield.certificate",
    "build_certificate": "shield.certificate",
    "check_policies": "shield.certificate",
    "load_certificate": "shield.certificate",
    "load_policies": "shield.certificate",
    "require_system": "shield.certificate",
    "write_certificate": "shield.certificate",
    "InputError": "shield.errors",
    "VerificationError": "shield.errors",
    "ReLUNetwork": "shield.network",
    "load_network": "shield.network",
    "save_network": "shield.network",
    "CheckResult": "shield.runtime.online",
    "OnlineChecker": "shield.runtime.online",
    "PairSets": "shield.certificate",
    "ShieldWrapper": "shield.runtime.wrapper",
    "EVENT_CODES": "shield.runtime.infos",
    "EVENT_NAMES": "shield.runtime.infos",
    "PairCache": "shield.verify.cache",
    "RunReport": "shield.verify.run",
    "VerifyOptions": "shield.verify.options",
    "parse_pairs": "shield.verify.inputs",
    "run_verification": "shield.verify.run",
    "verify_pairs": "shield.verify.backends",
    "PairResult": "shield.verify.rebar",
    "StepResult": "shield.verify.rebar",
    "verify_pair": "shield.verify.rebar",
    "verify_system": "shield.verify.rebar",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'shield' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
