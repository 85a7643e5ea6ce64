"""The operator override: a local Unix socket (the daemon's side, and the client's ``request``
that ``uwbposed ctl hover|land|resume|status`` uses).

Someone standing by can stop every robot without the wearer. ``hover`` and ``land`` hold every
robot (in its safe state, or landed) until ``resume``; the runners wake on the mailbox change,
so the command reaches the robots at once, not at their next tick.

Wire protocol (one request per connection): the client sends one line, ``hover``, ``land``,
``resume`` or ``status``; the server answers one JSON object and closes::

    {"ok": true, "override": "hover"}            {"ok": false, "error": "unknown command 'fly'"}

The socket is owner-only (0600) in a directory that is not world-writable (created 0700 when
the daemon makes it), so only the service user (and root) can drive the robots.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    from uwbposed.service import Service

log = structlog.get_logger("uwbposed.components.control")

SOCKET_NAME = "control.sock"
SYSTEM_DIR = Path("/run/uwbposed")  # systemd's RuntimeDirectory=uwbposed
REQUEST_TIMEOUT_S = 2.0  # a client that sends nothing for this long is dropped
MAX_REQUEST_BYTES = 256
COMMANDS = ("hover", "land", "resume", "status")


class ControlError(Exception):
    pass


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


def _prepare_dir(d: Path) -> None:
    if not d.exists():
        d.mkdir(mode=0o700, parents=True)
        return
    st = d.lstat()
    if not stat.S_ISDIR(st.st_mode):
        raise ControlError(f"{d} is not a directory")
    if st.st_uid not in (os.getuid(), 0):
        raise ControlError(f"{d} belongs to another user (uid {st.st_uid})")
    if st.st_mode & stat.S_IWOTH:
        # Anyone could swap our socket for theirs in a world-writable directory.
        raise ControlError(f"{d} is world-writable; put the control socket in a private directory")


def _remove_stale(path: Path) -> None:
    """Remove a socket left by a daemon that died; refuse if one is still listening there."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ControlError(f"{path} exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(str(path))
    except OSError:
        path.unlink(missing_ok=True)  # nobody answers: stale
        return
    finally:
        probe.close()
    raise ControlError(f"another uwbposed is already listening on {path}")


def bind_socket(path: Path) -> socket.socket:
    """A listening Unix socket at ``path``, owner-only (0600) from the moment it exists."""
    _prepare_dir(path.parent)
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
    sock.listen(8)
    sock.setblocking(False)
    return sock


def handle_request(service: Service, text: str) -> dict[str, Any]:
    command = text.strip().lower()
    if command == "status":
        return {"ok": True, "status": service.status()}
    if command in ("hover", "land", "resume"):
        service.override(command)
        return {"ok": True, "override": None if command == "resume" else command}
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
                reply = handle_request(service, text)
            # Overrides are state changes (INFO, and the service logs a WARNING); status polls are not.
            report = log.debug if text.strip() == "status" else log.info
            report("control_request", command=text.strip()[:40], ok=reply["ok"])
            writer.write(json.dumps(reply, default=str).encode("utf-8") + b"\n")
            await writer.drain()
        except (OSError, TimeoutError) as e:
            log.debug("control_client_dropped", error=str(e))
        finally:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()

    server = await asyncio.start_unix_server(serve, sock=sock, limit=MAX_REQUEST_BYTES * 4)
    log.info("control_listening", path=str(path))
    try:
        await asyncio.Event().wait()  # serve until the service cancels us
    finally:
        server.close()
        # Never swallow a cancel here; a client still connected only costs the wait.
        with contextlib.suppress(OSError, TimeoutError):
            await asyncio.wait_for(server.wait_closed(), 0.5)
        with contextlib.suppress(OSError):
            path.unlink()


# -- the client -----------------------------------------------------------------------------------
def request(path: Path, command: str, timeout_s: float = REQUEST_TIMEOUT_S) -> dict[str, Any]:
    """Send one command to the daemon and return its JSON answer (blocking; for the CLI)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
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
