"""The job store: SQLAlchemy 2 on SQLite (embedded default) or PostgreSQL (a plant).

Every method is one transaction, committed before it returns, so whatever the caller then
acknowledges (an event, an HTTP answer) is on disk. SQLite runs in WAL mode with
``synchronous=FULL``. Jobs are claimed per cell atomically (``FOR UPDATE SKIP LOCKED`` on
PostgreSQL), and a partial unique index allows at most one active motion job per cell.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import DateTime, bindparam, create_engine, event, func, select, text, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.store.models import ACTIVE_STATES, Event, Job
from service.store.records import JOBS, Records
from service.store.rows import IdempotencyConflict, check_text, job_dict, now, scoped_key, sqlite_pragmas

MIGRATIONS = Path(__file__).parent / "migrations"
MIGRATION_LOCK = 0x61726370_6F736501  # pg_advisory_xact_lock key of Store.migrate ("arcpose" + 1)
TERMINAL_STATES = ("cancelled", "failed", "succeeded", "interrupted")


_JOB_COLUMNS = [c for c in JOBS.c if c.name not in ("plan", "tasks")]  # the deferred ones


def _job_select(plan: bool):
    """SELECT of a job's columns for :func:`job_dict`, with the plan or not (never the tasks)."""
    return select(*_JOB_COLUMNS, JOBS.c.plan) if plan else select(*_JOB_COLUMNS)


class Store(Records):
    """Durable storage. ``url`` is a SQLAlchemy URL (``sqlite:///path`` or ``postgresql+psycopg://``)."""

    def __init__(self, url: str, migrate: bool = True) -> None:
        self.url = url
        self.engine: Engine = create_engine(
            url, pool_pre_ping=not url.startswith("sqlite"), future=True
        )  # a file needs no ping
        self.dialect = self.engine.dialect.name
        if self.dialect == "sqlite":
            event.listen(self.engine, "connect", sqlite_pragmas)
        self._session = sessionmaker(self.engine, expire_on_commit=False)
        if migrate:
            self.migrate()

    def migrate(self) -> None:
        """Bring the schema to the newest migration (Alembic ``upgrade head``)."""
        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS))
        with self.engine.begin() as conn:
            # Instances sharing a database may start together: one migrates, the others wait for
            # it (then find the schema at head) instead of failing on tables it just created.
            if self.dialect == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK})
            elif self.dialect == "sqlite":
                conn.exec_driver_sql("BEGIN IMMEDIATE")  # the write lock now; DDL in one transaction
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")

    def close(self) -> None:
        self.engine.dispose()

    def ping(self) -> bool:
        with self.engine.connect() as conn:
            return conn.execute(text("SELECT 1")).scalar() == 1

    def session(self) -> Session:
        return self._session()

    # -- jobs --------------------------------------------------------------------------------
    def create_job(
        self,
        cell: str,
        robot: str,
        plan: dict[str, Any],
        created_by: str,
        body_hash: str,
        idempotency_key: str | None = None,
    ) -> tuple[dict[str, Any], bool]:
        """Queue a job; returns (job, created). The same idempotency key with the same body gives
        the same job; with another body, :class:`IdempotencyConflict`."""
        check_text("robot", robot, 64)
        check_text("created_by", created_by, 64)
        shown = idempotency_key
        if idempotency_key is not None:
            if not idempotency_key:
                raise ValueError("an empty idempotency key is no key")
            idempotency_key = scoped_key(cell, created_by, idempotency_key)
            found = self._by_key(idempotency_key, body_hash, shown)
            if found is not None:
                return found, False
        t = now()
        job = Job(
            id=str(uuid.uuid4()),
            cell=cell,
            robot=robot,
            state="queued",
            plan=plan,
            progress={},
            created_by=created_by,
            idempotency_key=idempotency_key,
            body_hash=body_hash,
            created_at=t,
            updated_at=t,
        )
        try:
            with self.session() as s, s.begin():
                s.add(job)
                s.flush()
                s.add(Event(job_id=job.id, kind="state", data={"state": "queued"}, created_at=t))
        except IntegrityError:
            found = self._by_key(idempotency_key, body_hash, shown) if idempotency_key else None
            if found is None:
                raise
            return found, False
        return job_dict(job), True

    def _by_key(self, key: str, body_hash: str, shown: str | None) -> dict[str, Any] | None:
        with self.session() as s:
            j = s.scalars(select(Job).where(Job.idempotency_key == key)).first()
            if j is None:
                return None
            if j.body_hash != body_hash:
                raise IdempotencyConflict(f"idempotency key {shown!r} was used with a different body")
            return job_dict(j)

    def get_job(self, job_id: str, plan: bool = True) -> dict[str, Any] | None:
        """The job, or None; ``plan=False``: without its plan (None), which can be large."""
        # Core, not the ORM: the API reads jobs on every poll, and the ORM's identity map and
        # instance loading cost more than the query.
        with self.engine.connect() as conn:
            j = conn.execute(_job_select(plan).where(JOBS.c.id == job_id)).first()
            return job_dict(j, plan) if j else None

    def job_tasks(self, job_id: str) -> list[Any] | None:
        with self.session() as s:
            j = s.get(Job, job_id)
            return j.tasks if j else None

    def list_jobs(
        self, state: str | None = None, cell: str | None = None, limit: int = 50, offset: int = 0, plan: bool = True
    ) -> tuple[list[dict[str, Any]], int]:
        """A page of jobs, newest first, and the count of all that match (plans as in :meth:`get_job`)."""
        count, q = select(func.count()).select_from(JOBS), _job_select(plan)
        if state:
            count, q = count.where(JOBS.c.state == state), q.where(JOBS.c.state == state)
        if cell:
            count, q = count.where(JOBS.c.cell == cell), q.where(JOBS.c.cell == cell)
        with self.engine.connect() as conn:
            total = conn.execute(count).scalar()
            rows = conn.execute(q.order_by(JOBS.c.created_at.desc(), JOBS.c.id).limit(limit).offset(offset)).all()
            return [job_dict(j, plan) for j in rows], int(total or 0)

    def claim_next(self, cell: str) -> dict[str, Any] | None:
        """Atomically move the cell's oldest queued job to running; None if there is none, or if
        the cell already has an active job (the database's partial unique index decides)."""
        lock = " FOR UPDATE SKIP LOCKED" if self.dialect == "postgresql" else ""
        # A job resumed after an interruption keeps its first start time, and loses the error and
        # end time that the interruption gave it. :t is typed, so SQLite stores it like the ORM.
        sql = text(
            "UPDATE jobs SET state = 'running', started_at = COALESCE(started_at, :t), updated_at = :t, "
            "finished_at = NULL, error = NULL WHERE id = ("
            "SELECT id FROM jobs WHERE cell = :cell AND state = 'queued' ORDER BY created_at, id LIMIT 1"
            f"{lock}) RETURNING id"
        ).bindparams(bindparam("t", type_=DateTime(timezone=True)))
        t = now()
        try:
            with self.session() as s, s.begin():
                job_id = s.execute(sql, {"t": t, "cell": cell}).scalar()
                if job_id is None:
                    return None
                s.add(Event(job_id=job_id, kind="state", data={"state": "running"}, created_at=t))
        except IntegrityError:
            return None
        return self.get_job(job_id)

    def set_state(
        self,
        job_id: str,
        state: str,
        error: str | None = None,
        reason: str | None = None,
        only_from: Iterable[str] | None = None,
    ) -> int | None:
        """Change a job's state and log the event; returns the event id (None if not changed)."""
        t = now()
        with self.session() as s, s.begin():
            q = update(Job).where(Job.id == job_id)
            if only_from is not None:
                q = q.where(Job.state.in_(list(only_from)))
            values: dict[str, Any] = {"state": state, "updated_at": t}
            if error is not None:
                values["error"] = error
            if state in TERMINAL_STATES:
                values["finished_at"] = t
            if s.execute(q.values(**values)).rowcount == 0:
                return None
            ev = Event(
                job_id=job_id, kind="state", data={"state": state, "reason": reason, "error": error}, created_at=t
            )
            s.add(ev)
            s.flush()
            return ev.id

    def request_cancel(self, job_id: str, reason: str) -> str | None:
        """An operator's cancel, decided by the database in one transaction, so that it cannot lose
        a race with a claim: a queued or interrupted job becomes ``cancelled`` (nothing runs it);
        a running, pausing or paused one ``cancelling`` (its runner stops it before its next
        motion). Returns the job's state after the request ("cancelling" if it already was), or
        None if the job has ended or does not exist."""
        t = now()
        with self.session() as s, s.begin():
            for before, after in (
                (("queued", "interrupted"), "cancelled"),
                (("running", "pausing", "paused"), "cancelling"),
            ):
                values: dict[str, Any] = {"state": after, "updated_at": t}
                if after == "cancelled":
                    values["finished_at"] = t
                q = update(Job).where(Job.id == job_id, Job.state.in_(before)).values(**values)
                if s.execute(q).rowcount:
                    s.add(
                        Event(
                            job_id=job_id,
                            kind="state",
                            data={"state": after, "reason": reason, "error": None},
                            created_at=t,
                        )
                    )
                    return after
            state = s.scalar(select(Job.state).where(Job.id == job_id))
            return "cancelling" if state == "cancelling" else None

    def job_state(self, job_id: str) -> str | None:
        with self.session() as s:
            return s.scalar(select(Job.state).where(Job.id == job_id))

    def set_tasks(self, job_id: str, tasks: list[Any], plan: dict[str, Any] | None = None) -> None:
        with self.session() as s, s.begin():
            values: dict[str, Any] = {"tasks": tasks, "updated_at": now()}
            if plan is not None:
                values["plan"] = plan
            s.execute(update(Job).where(Job.id == job_id).values(**values))

    def mark_interrupted(self, cell: str) -> list[str]:
        """Jobs of ``cell`` that were active when the process died become ``interrupted``."""
        t = now()
        with self.session() as s, s.begin():
            ids = list(s.scalars(select(Job.id).where(Job.cell == cell, Job.state.in_(ACTIVE_STATES))))
            if ids:
                s.execute(
                    update(Job)
                    .where(Job.id.in_(ids))
                    .values(
                        state="interrupted", updated_at=t, finished_at=t, error="the service stopped during the job"
                    )
                )
                for i in ids:
                    s.add(
                        Event(
                            job_id=i,
                            kind="state",
                            data={"state": "interrupted", "reason": "the service stopped during the job"},
                            created_at=t,
                        )
                    )
            return ids

    def requeue_interrupted(self, job_id: str) -> bool:
        """An operator's resume of an interrupted job: back to queued, keeping its points."""
        return self.set_state(job_id, "queued", reason="resumed by an operator", only_from=["interrupted"]) is not None
