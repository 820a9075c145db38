"""The runtime shield: the online check of a certificate and the wrapper that acts on it.

:mod:`~shield.runtime.online` (is the uncertain current state certified?),
:mod:`~shield.runtime.kernels` (its compiled per-step hot path, numba),
:mod:`~shield.runtime.stack` (the backup policies in one call),
:mod:`~shield.runtime.wrapper` (the PettingZoo wrapper that flags or overrides actions),
:mod:`~shield.runtime.infos` (its flat, tensor-friendly infos and their event codes). It reads
certificates (:mod:`shield.certificate`) and knows nothing of the verifier.
"""

from shield.runtime.infos import EVENT_CODES, EVENT_NAMES, INFO_FORMATS
from shield.runtime.online import BACKENDS, BoxTester, CheckResult, OnlineChecker
from shield.runtime.stack import NetworkStack
from shield.runtime.wrapper import MODES, ShieldWrapper

__all__ = ["BACKENDS", "EVENT_CODES", "EVENT_NAMES", "INFO_FORMATS", "MODES", "BoxTester",
           "CheckResult", "NetworkStack", "OnlineChecker", "ShieldWrapper"]
