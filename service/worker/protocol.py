"""The worker's control socket: where it lies, the lock that says a worker is alive, and the
JSON-lines messages on it.

One worker per cell and data folder. It holds an exclusive ``flock`` on its lock file for its
whole life, so "the lock can be taken" means "no worker is alive", whatever happened to it. The
socket is a Unix socket, mode 0600, in the data folder (or, when that path is too long for a Unix
socket, in a folder of the user's own under the temporary folder, mode 0700): only the service's
own user can reach it, and nothing on the network can.
"""

from __future__ import annotations

import asyncio
import fcntl
import hashlib
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MAX_LINE = 8 * 1024 * 1024  # bytes of one message (an event of a long job's result is the largest)
SOCKET_PATH_MAX = 100  # bytes; Linux allows 107 for a Unix socket's path


class WorkerUnavailable(RuntimeError):
    """The cell's worker process cannot be reached (it is not running, or it went away)."""


@dataclass(frozen=True)
class WorkerPaths:
    socket: Path
    lock: Path


def paths_for(data_dir: Path, cell: str) -> WorkerPaths:
    """The socket and lock file of ``cell``'s worker for the data folder ``data_dir``."""
    folder = Path(data_dir).resolve()
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", cell)[:40] or "cell"
    sock = folder / f"worker-{name}.sock"
    if len(os.fsencode(sock)) > SOCKET_PATH_MAX:
        digest = hashlib.sha256(os.fsencode(sock)).hexdigest()[:20]
        sock = Path(tempfile.gettempdir()) / f"arcpose-{os.getuid()}" / f"{digest}.sock"
    return WorkerPaths(sock, folder / f"worker-{name}.lock")


def take_lock(path: Path) -> int | None:
    """The lock's file descriptor, held exclusively; ``None`` if a live worker holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def worker_alive(path: Path) -> bool:
    """Whether a worker holds the lock at ``path`` now (taking and freeing it if not)."""
    fd = take_lock(path)
    if fd is None:
        return True
    os.close(fd)
    return False


def prepare_socket_dir(sock: Path) -> None:
    """The socket's folder, private to this user when it is not the data folder."""
    if sock.parent.name.startswith("arcpose-"):
        sock.parent.mkdir(mode=0o700, exist_ok=True)
        os.chmod(sock.parent, 0o700)
    else:
        sock.parent.mkdir(parents=True, exist_ok=True)


def encode(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode() + b"\n"


async def send(writer: asyncio.StreamWriter, msg: dict[str, Any]) -> None:
    writer.write(encode(msg))
    await writer.drain()


async def receive(reader: asyncio.StreamReader) -> dict[str, Any] | None:
    """The next message, or ``None`` at the end of the stream. A line that is not a JSON object
    raises ``ValueError``."""
    line = await reader.readline()
    if not line:
        return None
    msg = json.loads(line)
    if not isinstance(msg, dict):
        raise ValueError("a worker message must be a JSON object")
    return msg


async def open_connection(sock: Path, timeout_s: float = 5.0) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """A connection to the worker's socket, or :class:`WorkerUnavailable`."""
    try:
        return await asyncio.wait_for(asyncio.open_unix_connection(sock, limit=MAX_LINE), timeout_s)
    except (OSError, TimeoutError) as exc:
        raise WorkerUnavailable(f"the cell's worker does not answer at {sock}: {exc}") from None


async def request(sock: Path, msg: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """One request on a connection of its own, and its reply (the local ``arcpose worker`` command)."""
    reader, writer = await open_connection(sock, timeout_s)
    try:
        await send(writer, msg)
        reply = await asyncio.wait_for(receive(reader), timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise WorkerUnavailable(f"the cell's worker did not reply: {exc}") from None
    finally:
        writer.close()
    if reply is None:
        raise WorkerUnavailable("the cell's worker closed the connection")
    return reply
