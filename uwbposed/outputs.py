"""Every file a command writes (recordings, models, model cards, datasets, reports) goes through here.

A file is written to a temporary file in the same folder, made with ``O_CREAT | O_EXCL |
O_NOFOLLOW`` under a name of its own (``.<name>.<random>.tmp``: a link planted at any name
is never written through), then put in place by ``os.link`` (fails if the name exists: nothing
is overwritten between the check and the write) or, with ``force``, ``os.replace`` (which
replaces a link itself, never what it points to). So a reader never sees half a file, and no
existing file, nor a file a link points to, is ever overwritten unless the user said ``--force``.
A device or a FIFO named as the output (``/dev/stdout``, ``/dev/null``) is written as a stream,
never replaced.

:func:`check` refuses an output before any work is done (one line, :class:`OutputError`).
:func:`writing` is for a file written as it grows (``record``): it is put in place as soon as it
is made, so what was written is kept whatever stops the command.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Literal, overload

from uwbposed.exits import EX_CANTCREAT, UwbposedError

FORCE_HINT = "add --force to overwrite it"


class OutputError(UwbposedError, OSError):
    """An output that must not be written (it exists, is a folder): the message is one line
    naming the file. (An OSError too: what catches a failed write catches it.)"""

    exit_code = EX_CANTCREAT


def check(path: str | Path, force: bool = False) -> Path:
    """The output's path, if it may be written: OutputError if something is there (a file, a
    link, even a dangling one) and ``force`` is not given, or a folder is there."""
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return p
    except OSError as e:
        raise OutputError(f"{p}: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{p}: is a folder, not a file")
    if _stream(st):
        return p
    if not force:
        what = "a link" if stat.S_ISLNK(st.st_mode) else "a file"
        raise OutputError(f"{p}: {what} is already there; {FORCE_HINT}")
    return p


def _stream(st: os.stat_result) -> bool:
    return stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)


def _open_stream(p: Path) -> int | None:
    """A device or FIFO at ``p`` opened for writing (None: not one)."""
    try:
        if not _stream(os.lstat(p)):
            return None
    except OSError:
        return None
    return os.open(p, os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC)


def _temporary(p: Path, mode: int = 0o666) -> tuple[int, Path]:
    """A new file beside ``p``, under a name nobody else chose, never through a link."""
    for _ in range(100):
        tmp = p.with_name(f".{p.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode), tmp
        except FileExistsError:
            continue
    raise OutputError(f"{p}: no free temporary name beside it")


def _publish(tmp: Path, p: Path, force: bool) -> None:
    if force:
        os.replace(tmp, p)
        return
    try:
        os.link(tmp, p, follow_symlinks=False)
    except FileExistsError:
        raise OutputError(f"{p}: a file is already there; {FORCE_HINT}") from None
    os.unlink(tmp)


_Text = contextlib.AbstractContextManager[IO[str]]
_Bytes = contextlib.AbstractContextManager[IO[bytes]]


@overload
def atomic(path: str | Path, *, force: bool = ..., binary: Literal[False] = ...) -> _Text: ...
@overload
def atomic(path: str | Path, *, force: bool = ..., binary: Literal[True]) -> _Bytes: ...
def atomic(path: str | Path, *, force: bool = False, binary: bool = False) -> contextlib.AbstractContextManager[Any]:
    """``with atomic(path) as f: f.write(...)``: the file is in place, whole, once the block
    ends without an exception; else nothing is left (see the module)."""
    return _atomic(check(path, force), force, binary)


@contextlib.contextmanager
def _atomic(p: Path, force: bool, binary: bool) -> Iterator[IO[Any]]:
    stream = _open_stream(p)
    if stream is not None:
        with (os.fdopen(stream, "wb") if binary else os.fdopen(stream, "w", encoding="utf-8", newline="\n")) as f:
            yield f
        return
    fd, tmp = _temporary(p)
    try:
        with (os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline="\n")) as f:
            yield f
        _publish(tmp, p, force)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_bytes(path: str | Path, data: bytes, *, force: bool = False) -> Path:
    with atomic(path, force=force, binary=True) as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str, *, force: bool = False) -> Path:
    with atomic(path, force=force) as f:
        f.write(text)
    return Path(path)


def writing(path: str | Path, *, force: bool = False) -> IO[str]:
    """A new text file put in place at once (made as :func:`atomic` makes it), to be written as
    it grows: what was written is kept if the command stops (``record``)."""
    p = check(path, force)
    stream = _open_stream(p)
    if stream is not None:
        return os.fdopen(stream, "w", encoding="utf-8", newline="\n")
    fd, tmp = _temporary(p)
    try:
        _publish(tmp, p, force)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return os.fdopen(fd, "w", encoding="utf-8", newline="\n")
