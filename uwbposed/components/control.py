"""The operator override: a local Unix socket (the daemon's side, and the client's ``request``
that ``uwbposed ctl arm|disarm|hover|land|resume|stance|status`` uses).

Someone standing by can stop every robot without the wearer. ``hover`` and ``land`` hold every
robot (in its safe state, or landed) until ``resume``; the runners wake on the mailbox change,
so the command reaches the robots at once, not at their next tick. ``arm`` says "the wearer stands
in standby now": the next seconds take the stance anchor and the standby calibration, and arm the
wearer (the reply comes once they have, or says why not); ``disarm`` takes the arming back (the
robots go to their safe state). ``stance`` is ``arm``.

Wire protocol (one request per connection): the client sends one line, ``arm``, ``disarm``,
``hover``, ``land``, ``resume``, ``stance``, ``status`` or ``ui-url``; the server answers one JSON object and closes::

    {"ok": true, "override": "hover"}            {"ok": false, "error": "unknown command 'fly'"}

The socket is owner-only (0600) in a directory nobody else can write (created 0700 when the
daemon makes it), so only the service user (and root) can drive the robots. Both sides check the
other: the daemon serves only peers of its own user or root (SO_PEERCRED), and the client talks
only to a socket that no other user could have put there (:func:`check_socket`: its directory
and the socket belong to the client's user or root, or the directory was made by root, as
systemd's ``RuntimeDirectory=``) and whose listening process is the socket's owner or root. An
impostor's socket (``/tmp/uwbposed-<uid>/`` made first by another user) is refused loudly.

At most ``MAX_CONNECTIONS`` clients at once (:mod:`uwbposed.components.listen`); one more is
answered ``busy`` and closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from uwbposed.components.listen import Doorman, fd_limit
from uwbposed.exits import EX_NOPERM, UnavailableError

if TYPE_CHECKING:
    from uwbposed.service import Service

log = structlog.get_logger("uwbposed.components.control")

SOCKET_NAME = "control.sock"
SYSTEM_DIR = Path("/run/uwbposed")  # systemd's RuntimeDirectory=uwbposed
REQUEST_TIMEOUT_S = 2.0  # a client that sends nothing for this long is dropped
MAX_REQUEST_BYTES = 256
MAX_CONNECTIONS = 8  # clients at once
ACCEPT_RATE_PER_S = 200.0
FD_RESERVE_FRACTION = 16  # stops accepting with fewer than limit/16 descriptors left (the view stops at 1/4)
BUSY = b'{"ok": false, "error": "busy: too many control connections at once"}\n'
COMMANDS = ("arm", "disarm", "hover", "land", "resume", "stance", "status", "ui-url")


class ControlError(UnavailableError):
    """The control socket cannot be served or reached."""


class UntrustedSocket(ControlError):
    """The socket, its directory or the process behind it could be another user's."""

    exit_code = EX_NOPERM


class SocketRefused(ControlError):
    """The daemon cannot serve its control socket where it was told to: the operator could not
    hold the robots, so it does not start (and restarting would not help)."""

    exit_code = EX_NOPERM


def _user_dir() -> Path:
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "uwbposed"
    return Path(f"/tmp/uwbposed-{os.getuid()}")  # made 0700, checked to be ours


def candidate_paths() -> list[Path]:
    """Where the daemon puts its socket when the config does not say, in order of preference."""
    out = []
    runtime = os.environ.get("RUNTIME_DIRECTORY")  # set by systemd for RuntimeDirectory=
    if runtime:
        out.append(Path(runtime.split(":")[0]) / SOCKET_NAME)
    out.append(SYSTEM_DIR / SOCKET_NAME)
    out.append(_user_dir() / SOCKET_NAME)
    return out


def server_path(configured: Path | None) -> Path:
    """The socket the daemon listens on: the configured one, else the first usable default."""
    if configured is not None:
        return configured
    for p in candidate_paths():
        if p.parent.is_dir() and os.access(p.parent, os.W_OK | os.X_OK):
            return p
    return _user_dir() / SOCKET_NAME


def client_path(given: Path | None) -> Path:
    """The socket ``ctl`` talks to: the given one, else the first default that exists."""
    if given is not None:
        return given
    paths = candidate_paths()
    for p in paths:
        with contextlib.suppress(OSError):
            if stat.S_ISSOCK(p.stat().st_mode):
                return p
    raise ControlError("no uwbposed control socket found (looked at " + ", ".join(map(str, paths))
                       + "); is the daemon running? pass --socket PATH")


def prepare_dir(d: Path) -> None:
    """The daemon's runtime directory: made 0700 if missing, else refused unless it is ours (or
    root's) and nobody else can write in it."""
    if not d.exists():
        d.mkdir(mode=0o700, parents=True)
        return
    st = d.lstat()
    if not stat.S_ISDIR(st.st_mode):
        raise SocketRefused(f"{d} is not a directory")
    if st.st_uid not in (os.getuid(), 0):
        raise SocketRefused(f"{d} belongs to another user (uid {st.st_uid}), who could pose as this daemon; "
                           "set XDG_RUNTIME_DIR or control.socket to a directory of your own")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        # Anyone else could swap our socket for theirs in a directory they can write.
        raise SocketRefused(f"{d} is writable by other users; put the control socket in a private directory")


def _trusted(uid: int) -> bool:
    return uid in (os.getuid(), 0)


def check_socket(path: Path) -> None:
    """Refuse (:class:`UntrustedSocket`) a control socket another user could have made: its
    directory must be nobody else's to write in, and belong to this user or root, or have been
    made by root (in a root-owned directory nobody else can write, as /run/uwbposed); the socket
    must be the directory owner's, this user's or root's, and owner-only as the daemon makes it."""
    d = Path(os.path.realpath(path.parent))
    st = d.stat()
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise UntrustedSocket(f"{d} is writable by other users: anyone could have put {path.name} there")
    if not _trusted(st.st_uid):
        parent = d.parent.stat()
        if not (parent.st_uid == 0 and not parent.st_mode & (stat.S_IWGRP | stat.S_IWOTH)):
            raise UntrustedSocket(f"{d} belongs to uid {st.st_uid}, not to you (uid {os.getuid()}) or root: "
                                  "another user may be posing as the daemon")
    sst = (d / path.name).lstat()
    if not stat.S_ISSOCK(sst.st_mode):
        raise UntrustedSocket(f"{path} is not a socket")
    if sst.st_uid not in (os.getuid(), 0, st.st_uid):
        raise UntrustedSocket(f"{path} belongs to uid {sst.st_uid}, not to the directory's owner, you or root")
    if stat.S_IMODE(sst.st_mode) & 0o077:
        raise UntrustedSocket(f"{path} is not owner-only (mode {stat.S_IMODE(sst.st_mode):o}): "
                              "uwbposed never makes it so")


def peer_uid(sock: socket.socket) -> int:
    """The user id of the process at the other end of a connected Unix socket (SO_PEERCRED)."""
    _, uid, _ = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    return int(uid)


def _remove_stale(path: Path) -> None:
    """Remove a socket left by a daemon that died; refuse if one is still listening there."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise SocketRefused(f"{path} exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(str(path))
    except OSError:
        path.unlink(missing_ok=True)  # nobody answers: stale
        return
    finally:
        probe.close()
    raise SocketRefused(f"another uwbposed is already listening on {path}")


def preflight(configured: Path | None) -> Path:
    """Where the daemon will listen, checked before anything is opened: a directory that is not
    ours to trust, or another daemon on the socket, is a ControlError (``run`` refuses to start:
    a daemon whose operator cannot stop its robots must not drive them)."""
    path = server_path(configured)
    prepare_dir(path.parent)
    _remove_stale(path)
    return path


def bind_socket(path: Path) -> socket.socket:
    """A listening Unix socket at ``path``, owner-only (0600) from the moment it exists."""
    prepare_dir(path.parent)
    _remove_stale(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)  # the socket file is created by bind(): make it 0600 right away
    try:
        sock.bind(str(path))
    except OSError:
        sock.close()
        raise
    finally:
        os.umask(old)
    os.chmod(path, 0o600)
    sock.listen(MAX_CONNECTIONS * 4)
    sock.setblocking(False)
    return sock


async def handle_request(service: Service, text: str) -> dict[str, Any]:
    command = text.strip().lower()
    if command == "status":
        return {"ok": True, "status": service.status()}
    if command in ("hover", "land", "resume"):
        service.override(command, via="ctl")
        return {"ok": True, "override": None if command == "resume" else command}
    if command in ("arm", "stance"):  # stance: the anchor taken anew, which is an arming
        return await service.arm()
    if command == "disarm":
        return service.disarm()
    if command == "ui-url":
        if service.ui_url is None:
            return {"ok": False, "error": "the live view is not running (no ui: section in the config, or it failed)"}
        return {"ok": True, "url": service.ui_url}
    return {"ok": False, "error": f"unknown command {command[:40]!r}; commands are {', '.join(COMMANDS)}"}


async def control_component(service: Service) -> None:
    """A Service component: serve the control socket until cancelled, then remove it."""
    path = server_path(service.config.root.control.socket)
    try:
        sock = bind_socket(path)
    except (OSError, ControlError) as e:
        # The robots still run under their own fail-safe; the operator must know ctl is off.
        log.error("control_socket_failed", path=str(path), error=str(e))
        return
    service.control_socket = path

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            try:
                async with asyncio.timeout(REQUEST_TIMEOUT_S):
                    data = await reader.readline()
            except ValueError:  # no newline within the reader's limit: not one of our requests
                data = b"x" * (MAX_REQUEST_BYTES + 1)
            text = data.decode("utf-8", errors="replace")
            if len(data) > MAX_REQUEST_BYTES:
                reply: dict[str, Any] = {"ok": False, "error": "request too long"}
            else:
                reply = await handle_request(service, text)
            # The service logs overrides (a WARNING, rate-limited); the rest are not state changes.
            report = log.debug if text.strip() in ("status", "ui-url", "hover", "land", "resume") else log.info
            report("control_request", command=text.strip()[:40], ok=reply["ok"])
            writer.write(json.dumps(reply, default=str).encode("utf-8") + b"\n")
            await writer.drain()
        except (OSError, TimeoutError) as e:
            log.debug("control_client_dropped", error=str(e))
        finally:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()

    clients: set[asyncio.Task[None]] = set()

    async def admit(conn: socket.socket) -> None:
        reader, writer = await asyncio.open_unix_connection(sock=conn, limit=MAX_REQUEST_BYTES * 4)
        task = asyncio.create_task(serve(reader, writer), name="control-client")
        clients.add(task)
        task.add_done_callback(clients.discard)

    def check(conn: socket.socket) -> str | None:
        return None if _trusted(peer_uid(conn)) else "peer"  # the socket's mode is not all that stands guard

    doorman = Doorman("control", sock, admit, limit=MAX_CONNECTIONS, rate_per_s=ACCEPT_RATE_PER_S,
                reserve=fd_limit() // FD_RESERVE_FRACTION, refusal=BUSY, check=check)
    log.info("control_listening", path=str(path))
    try:
        await doorman.serve()  # until the service cancels us
    finally:
        sock.close()
        doorman.refusals.close()
        for t in clients:
            t.cancel()
        # Never swallow a cancel here; a client still connected only costs the wait.
        if clients:
            await asyncio.wait(clients, timeout=0.5)
        with contextlib.suppress(OSError):
            path.unlink()


# -- the client -----------------------------------------------------------------------------------
def request(path: Path, command: str, timeout_s: float = REQUEST_TIMEOUT_S) -> dict[str, Any]:
    """Send one command to the daemon and return its JSON answer (blocking; for the CLI). Raises
    :class:`UntrustedSocket` before sending anything to a socket another user could have made."""
    check_socket(path)
    owner = path.lstat().st_uid
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        uid = peer_uid(s)
        if uid != owner and not _trusted(uid):
            raise UntrustedSocket(f"the process listening on {path} runs as uid {uid}, not as the socket's owner "
                                  f"(uid {owner}), you or root: another user may be posing as the daemon")
        s.sendall(command.encode("ascii") + b"\n")
        chunks: list[bytes] = []
        while True:
            try:
                data = s.recv(65536)
            except ConnectionResetError:
                if not chunks:
                    raise
                break  # the server closed with some of a too-long request unread: the answer is in
            if not data:
                break
            chunks.append(data)
    answer: dict[str, Any] = json.loads(b"".join(chunks))
    return answer
