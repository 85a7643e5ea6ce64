"""The command line's exit codes, from sysexits.h, so scripts and systemd can tell failures apart
(systemd's unit does not restart on EX_CONFIG), and the one error base of the package.

Every refusal the package raises is a :class:`UwbposedError`: one line of text a person can act
on (or one a field, ``lines()``), and the exit code its class carries. The command line maps an
error to its code here and nowhere else (:func:`exit_code`), so the same refusal exits the same
way from every command.
"""

from __future__ import annotations

import sys
from typing import ClassVar, TextIO

EX_OK = 0
EX_ABORTED = 1  # the user quit, or an operation was refused
EX_USAGE = 64
EX_DATAERR = 65
EX_NOINPUT = 66
EX_UNAVAILABLE = 69
EX_SOFTWARE = 70
EX_CANTCREAT = 73  # an output file cannot be created
EX_IOERR = 74
EX_NOPERM = 77
EX_CONFIG = 78
EX_INTERRUPTED = 130  # Ctrl-C outside the daemon's own handling (128 + SIGINT, as a shell reports it)


class UwbposedError(Exception):
    """A refusal: its text says what is wrong and what to do (``lines()``: one entry a mistake,
    for errors that name several), and its class says how the command line exits on it."""

    exit_code: ClassVar[int] = EX_SOFTWARE
    prefix: ClassVar[str] = "error"  # what the command line prints before each line

    def lines(self) -> list[str]:
        """The errors, one an entry (most: one, the message)."""
        return [str(self) or type(self).__name__]


class UsageError(UwbposedError):
    """A command line option the command cannot take."""

    exit_code = EX_USAGE


class DataError(UwbposedError):
    """An input file whose content is not what it must be."""

    exit_code = EX_DATAERR


class NoInputError(UwbposedError):
    """An input file that is not there or cannot be read."""

    exit_code = EX_NOINPUT


class UnavailableError(UwbposedError):
    """A device, daemon or peer that is not there."""

    exit_code = EX_UNAVAILABLE


def exit_code(e: BaseException) -> int:
    """The exit code of an error: its class's for a UwbposedError, EX_SOFTWARE for anything else."""
    return e.exit_code if isinstance(e, UwbposedError) else EX_SOFTWARE


def report(e: UwbposedError, out: TextIO | None = None) -> int:
    """Print the error, one line a mistake, and return its exit code."""
    out = out or sys.stderr
    for line in e.lines():
        print(f"{e.prefix}: {line}", file=out)
    return exit_code(e)
