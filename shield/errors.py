"""The errors of the proof side, typed so that callers can tell a bad input from a failed proof.

:class:`InputError` names the *field* (a parameter or a file field) it is about, never a command
line flag: the ``rebar`` CLI maps fields to its flags when it prints the message.
"""

from __future__ import annotations

__all__ = ["InputError", "MissingExtraError", "ResumeError", "VerificationError", "WorkerError"]


class InputError(ValueError):
    """A bad input to the verifier or the shield, about one named field.

    ``str(err)`` is ``"<field>: <message>"``; :attr:`field` and :attr:`message` are the two parts.

    :param field: the parameter or file field at fault (``"pairs"``, ``"time_limit"``, ...).
    :param message: what is wrong with it.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.field, self.message))


class ResumeError(InputError):
    """An existing certificate cannot be resumed: it was computed for another system, other
    policies, directions or options (field ``"resume"``)."""

    def __init__(self, message: str, field: str = "resume") -> None:
        super().__init__(field, message)

    def __reduce__(self):
        return (type(self), (self.message, self.field))


class VerificationError(RuntimeError):
    """HiGHS ended a MILP in a state that gives no sound answer (error, unknown, unbounded...)."""


class WorkerError(RuntimeError):
    """A worker process of a run failed in a way a retry does not mend: a job killed two workers
    (out of memory, killed from outside), or a worker imported another version of the verifier.
    The ``rebar`` CLI prints the message (one line, exit code 2); the finished pairs are kept."""


class MissingExtraError(ImportError):
    """A feature needs an optional package that is not installed (``pip install
    'rebar-env[<extra>]'``, named in the message); the ``rebar`` CLI prints the message without a
    traceback.

    :param message: what needed the package, and how to install it.
    :param name: the missing package's import name (``"onnx"``).
    :param extra: the extra of ``rebar-env`` that installs it (``"onnx"``).
    """

    def __init__(self, message: str, name: str, extra: str) -> None:
        super().__init__(message, name=name)
        self.extra = extra

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.msg, self.name, self.extra))
