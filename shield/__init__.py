"""The proof side of rebar-env: policies as ReLU networks, the ReBAR verifier and certificates.

Sub-modules: :mod:`shield.network` (policy files), :mod:`shield.bounds` (interval and LP bounds),
:mod:`shield.milp` (the pair MILP), :mod:`shield.cells` and :mod:`shield.crown` (the cell bound,
``method="cells"``), :mod:`shield.rebar` (RBPOAs, ``verify_pair``/``verify_system``),
:mod:`shield.certificate` (the certificate file), :mod:`shield.parallel` (ReBAR-MA: all pairs
in parallel, resume, cache), :mod:`shield.rbpua` (sampled under-approximations)
and :mod:`shield.plot` (figures); the online check (:mod:`shield.online`) and the runtime
shield (:mod:`shield.wrapper`), whose per-step hot path is compiled (:mod:`shield.kernels`,
numba; imported when a checker or wrapper is first built).
"""

from shield.certificate import (
    Certificate,
    build_certificate,
    check_policies,
    load_certificate,
    write_certificate,
)
from shield.network import ReLUNetwork, load_network, save_network
from shield.online import CheckResult, OnlineChecker, PairSets
from shield.parallel import (
    PairCache,
    RunReport,
    VerifyOptions,
    parse_pairs,
    run_verification,
    verify_pairs,
)
from shield.rebar import PairResult, StepResult, VerificationError, verify_pair, verify_system
from shield.wrapper import ShieldWrapper

__all__ = [
    "Certificate",
    "CheckResult",
    "OnlineChecker",
    "PairSets",
    "ShieldWrapper",
    "PairCache",
    "PairResult",
    "ReLUNetwork",
    "RunReport",
    "StepResult",
    "VerificationError",
    "VerifyOptions",
    "build_certificate",
    "check_policies",
    "load_certificate",
    "load_network",
    "parse_pairs",
    "run_verification",
    "save_network",
    "verify_pair",
    "verify_pairs",
    "verify_system",
    "write_certificate",
]
