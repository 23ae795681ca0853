"""What a running job produces (events, points, poses, results), the model registry and the audit
log: the store's methods over them, one transaction each (a mixin of :class:`service.store.Store`)."""

from __future__ import annotations

import uuid
from typing import Any

from sqlalchemy import func, select, update

from service.store.models import Audit, Event, Job, Model, Point, Pose, Result
from service.store.rows import check_text, iso, now

POINTS, POSES, JOBS, EVENTS = Point.__table__, Pose.__table__, Job.__table__, Event.__table__
_POINT_COLUMNS = [POINTS.c[k] for k in ("id", "set", "sweep", "point", "pass", "attempt", "joints_deg", "xyz_mm")] + [
    POINTS.c.measured_at
]


class Records:
    """Methods of :class:`service.store.Store` (which holds ``engine``, ``session`` and ``dialect``)."""

    # -- what a running job produces ---------------------------------------------------------
    def record(self, job_id: str, kind: str, data: dict[str, Any], progress: dict[str, Any] | None = None) -> int:
        """Store one engine event (a point, a pose or anything else) with its row, and the job's
        progress, in one transaction. Returns the event id, which is the SSE id."""
        t = now()
        # Core statements on a connection of its own: a point is stored while the robot waits, and
        # the ORM's unit of work took twice the CPU of the statements themselves.
        with self.engine.begin() as conn:
            if kind == "point":
                conn.execute(
                    POINTS.insert(),
                    {
                        "job_id": job_id,
                        "set": data["set"],
                        "sweep": data["sweep"],
                        "point": data["point"],
                        "pass": data["pass"],
                        "attempt": data["attempt"],
                        "joints_deg": data["joints_deg"],
                        "xyz_mm": data["xyz_mm"],
                        "measured_at": t,
                    },
                )
            elif kind == "pose":
                conn.execute(
                    POSES.insert(),
                    {"job_id": job_id, "set": data["set"], "sweep": data["sweep"], "pass": data["pass"], "data": data},
                )
            if progress is not None:
                conn.execute(JOBS.update().where(JOBS.c.id == job_id), {"progress": progress, "updated_at": t})
            row = {"job_id": job_id, "kind": kind, "data": data, "created_at": t}
            return int(conn.execute(EVENTS.insert(), row).inserted_primary_key[0])

    def points(self, job_id: str, limit: int = 1000, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
        # Core rows, not ORM instances: dashboards poll these pages (half the CPU per page).
        with self.engine.connect() as conn:
            total = conn.execute(select(func.count()).select_from(POINTS).where(POINTS.c.job_id == job_id)).scalar()
            rows = conn.execute(
                select(*_POINT_COLUMNS)
                .where(POINTS.c.job_id == job_id)
                .order_by(POINTS.c.id)
                .limit(limit)
                .offset(offset)
            ).all()
            out = [dict(r._mapping) for r in rows]
            for p in out:
                p["measured_at"] = iso(p["measured_at"])
            return out, int(total or 0)

    def poses(self, job_id: str) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            q = select(POSES.c.data).where(POSES.c.job_id == job_id).order_by(POSES.c.id)
            return list(conn.execute(q).scalars())

    def completed_sweeps(self, job_id: str) -> list[dict[str, Any]]:
        """Sweeps with a fitted pose, each with the points of the pass that gave it."""
        with self.session() as s:
            out = []
            for pose in s.scalars(select(Pose).where(Pose.job_id == job_id).order_by(Pose.id)):
                pts = s.scalars(
                    select(Point)
                    .where(Point.job_id == job_id, Point.sweep == pose.sweep, Point.pass_ == pose.pass_)
                    .order_by(Point.point)
                ).all()
                out.append(
                    {
                        "set": pose.set,
                        "sweep": pose.sweep,
                        "joints_deg": [p.joints_deg for p in pts],
                        "xyz_mm": [p.xyz_mm for p in pts],
                    }
                )
            return out

    def last_passes(self, job_id: str) -> dict[str, int]:
        """The highest pass number stored for each sweep of the job (a resumed run counts on)."""
        with self.session() as s:
            rows = s.execute(
                select(Point.sweep, func.max(Point.pass_)).where(Point.job_id == job_id).group_by(Point.sweep)
            ).all()
            return {sweep: int(p) for sweep, p in rows}

    def last_event_id(self, job_id: str) -> int:
        """The id of the job's newest stored event (0 if none)."""
        with self.session() as s:
            return int(s.scalar(select(func.max(Event.id)).where(Event.job_id == job_id)) or 0)

    def events(self, job_id: str, after: int = 0, limit: int = 1000) -> list[dict[str, Any]]:
        with self.session() as s:
            rows = s.scalars(
                select(Event).where(Event.job_id == job_id, Event.id > after).order_by(Event.id).limit(limit)
            ).all()
            return [{"id": e.id, "kind": e.kind, "data": e.data, "at": iso(e.created_at)} for e in rows]

    def save_result(self, job_id: str, report: dict[str, Any], model_id: str | None) -> None:
        with self.session() as s, s.begin():
            s.merge(Result(job_id=job_id, report=report, model_id=model_id))
            s.execute(update(Job).where(Job.id == job_id).values(model_id=model_id, updated_at=now()))

    def result(self, job_id: str) -> dict[str, Any] | None:
        with self.session() as s:
            r = s.get(Result, job_id)
            return None if r is None else {"report": r.report, "model_id": r.model_id}

    # -- models ------------------------------------------------------------------------------
    def add_model(self, model: dict[str, Any], source: str, statistics: dict[str, Any] | None = None) -> str:
        check_text("name", str(model.get("name", "robot")), 64)
        check_text("source", source, 80)
        mid = str(uuid.uuid4())
        with self.session() as s, s.begin():
            s.add(
                Model(
                    id=mid,
                    name=str(model.get("name", "robot")),
                    model=model,
                    source=source,
                    statistics=statistics,
                    created_at=now(),
                )
            )
        return mid

    def get_model(self, model_id: str) -> dict[str, Any] | None:
        with self.session() as s:
            m = s.get(Model, model_id)
            return None if m is None else self._model_dict(m)

    def list_models(self, limit: int = 100, offset: int = 0) -> tuple[list[dict[str, Any]], int]:
        with self.session() as s:
            total = s.scalar(select(func.count()).select_from(Model))
            rows = s.scalars(select(Model).order_by(Model.created_at.desc()).limit(limit).offset(offset)).all()
            return [self._model_dict(m) for m in rows], int(total or 0)

    @staticmethod
    def _model_dict(m: Model) -> dict[str, Any]:
        return {
            "id": m.id,
            "name": m.name,
            "model": m.model,
            "source": m.source,
            "statistics": m.statistics,
            "created_at": iso(m.created_at),
        }

    # -- audit -------------------------------------------------------------------------------
    def audit(self, actor: str, action: str, job_id: str | None, detail: dict[str, Any] | None = None) -> None:
        with self.session() as s, s.begin():
            s.add(Audit(at=now(), actor=actor, action=action, job_id=job_id, detail=detail or {}))

    def audit_log(self, limit: int = 100, offset: int = 0) -> list[dict[str, Any]]:
        with self.session() as s:
            rows = s.scalars(select(Audit).order_by(Audit.id.desc()).limit(limit).offset(offset)).all()
            return [
                {
                    "id": a.id,
                    "at": iso(a.at),
                    "actor": a.actor,
                    "action": a.action,
                    "job_id": a.job_id,
                    "detail": a.detail,
                }
                for a in rows
            ]

    def count_jobs(self) -> int:
        with self.session() as s:
            return int(s.scalar(select(func.count()).select_from(Job)) or 0)
