"""The store's refusals and the helpers that turn rows into dictionaries (times as ISO 8601, UTC)."""

from __future__ import annotations

import hashlib
import sqlite3
import time
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Row

from metrology.errors import InputError
from service.store.models import Job


class IdempotencyConflict(Exception):
    """The idempotency key was used before with a different request body."""


class ActiveJobExists(Exception):
    """The cell already has an active motion job."""


def scoped_key(cell: str, caller: str, key: str) -> str:
    """The stored form of an idempotency key: the same key from another cell or another caller
    is another key (a digest, so any key fits the column)."""
    digest = hashlib.sha256("\x1f".join((cell, caller, key)).encode()).hexdigest()
    return f"k1:{digest}"


def check_text(where: str, value: str, max_len: int) -> str:
    """A string about to be stored: at most ``max_len`` characters (the column's size, which
    PostgreSQL enforces and SQLite does not) and no control characters (it may reach a log line
    or an HTTP header). InputError otherwise."""
    if len(value) > max_len:
        raise InputError(where, f"at most {max_len} characters, got {len(value)}")
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise InputError(where, "must not hold control characters")
    return value


def now() -> datetime:
    return datetime.now(UTC)


def iso(t: datetime | None) -> str | None:
    if t is None:
        return None
    if t.tzinfo is None:  # SQLite drops the zone; everything is stored in UTC
        t = t.replace(tzinfo=UTC)
    return t.isoformat()


def job_dict(j: Job | Row, plan: bool = True) -> dict[str, Any]:
    """A job (an ORM instance or a row of its columns) as a dict; ``plan=False`` leaves the plan
    (a deferred column) unread, as None."""
    return {
        "id": j.id,
        "cell": j.cell,
        "robot": j.robot,
        "state": j.state,
        "plan": j.plan if plan else None,
        "progress": j.progress or {},
        "error": j.error,
        "created_by": j.created_by,
        "created_at": iso(j.created_at),
        "updated_at": iso(j.updated_at),
        "started_at": iso(j.started_at),
        "finished_at": iso(j.finished_at),
        "model_id": j.model_id,
    }


def sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA busy_timeout=10000")
    # WAL is a property of the file. Switching a new file to it needs a lock that SQLite does not
    # wait for (it answers "database is locked" at once) if another connection, e.g. another
    # instance starting at the same moment, holds one: try again until it is WAL.
    deadline = time.monotonic() + 10.0
    while True:
        try:
            mode = cur.execute("PRAGMA journal_mode").fetchone()[0]
            if mode == "wal" or cur.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal":
                break
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
        time.sleep(0.02)
    cur.execute("PRAGMA synchronous=FULL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()
