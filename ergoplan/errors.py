"""The error hierarchy: every message a user sees names the file, the field, what was found and
what was expected, on one line.

``ProblemError`` and ``FlagError`` are bad input (exit 2); ``ResourceError`` refuses a request that
would not fit in memory before anything is allocated (exit 2); ``SolverError`` is a solver that broke
in a way no fallback covers (exit 1).
"""
from __future__ import annotations


class ErgoplanError(Exception):
    """Base of all errors ergoplan raises on purpose."""

    exit_code = 1


class ProblemError(ErgoplanError, ValueError):
    """A problem (or sweep) file that cannot be used.

    ``source`` is the file, ``field`` the dotted path of the offending entry (``components[2].cov``).
    """

    exit_code = 2

    def __init__(self, source: str, field: str, message: str):
        self.source = str(source)
        self.field = field
        self.message = message
        super().__init__(f"{self.source}: {field}: {message}" if field else f"{self.source}: {message}")


class FlagError(ErgoplanError, ValueError):
    """A command-line flag with a value that cannot be used."""

    exit_code = 2

    def __init__(self, flag: str, message: str):
        self.flag = flag
        super().__init__(f"{flag}: {message}")


class ResourceError(ErgoplanError, MemoryError):
    """A grid, horizon or team too large for the configured limits (refused before allocating).

    ``field`` the problem field that makes it large and ``detail`` what is wrong with it, when the guard
    knows them (its message is then "<source>: <field>: <detail>"): a caller that took the value from a
    flag instead (``--steps`` for run.steps) can name the flag."""

    exit_code = 2

    def __init__(self, message: str, *, field: str | None = None, detail: str | None = None):
        super().__init__(message)
        self.field, self.detail = field, detail


class OutputError(ErgoplanError):
    """The file system refused an output the ``--out`` checks had let through (a full disk, a quota, a
    file-size limit, a read-only or failing device): one line naming the output, exit 1, and the
    invocation's outputs are taken back like after any failure. ``path`` the output as the user will
    know it (``str``), ``reason`` the system's words, ``flag`` the flag that named it (None: the
    command's standard output)."""

    exit_code = 1

    def __init__(self, path: str, reason: str, flag: str | None = "--out"):
        self.path, self.reason, self.flag = path, reason, flag
        super().__init__(f"{flag + ': ' if flag else ''}cannot write {path}: {reason}")

    def __reduce__(self):   # across a process boundary (a worker's write)
        return type(self), (self.path, self.reason, self.flag)


class SolverError(ErgoplanError, RuntimeError):
    """A solver failed and no fallback applies; the message carries a hint."""

    exit_code = 1


def one_line(exc: BaseException, *, kind: bool = False) -> str:
    """The message of ``exc`` on one line (whitespace collapsed); ``kind``: prefixed with its type
    unless ergoplan raised it on purpose (then the message already says what is wrong)."""
    text = " ".join(str(exc).split())
    if kind and not isinstance(exc, ErgoplanError):
        return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text
