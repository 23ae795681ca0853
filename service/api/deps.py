"""What routes depend on: the app context and the caller, as typed aliases."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer, SecurityScopes

from service.api.read_cache import ReadCache
from service.api.security import ANONYMOUS, authorize
from service.app.jobs import CellRunner
from service.runner.devices import Cell
from service.settings import Settings
from service.store import Store
from service.worker.client import RemoteCell, RemoteRunner


@dataclass
class Context:
    settings: Settings
    store: Store
    cell: Cell | RemoteCell  # the devices here, or as the cell's worker process reports them
    runner: CellRunner | RemoteRunner
    metrics: Any
    publisher: Any = None  # service.mqtt.MqttPublisher when [mqtt] is configured
    reads: ReadCache = field(default_factory=ReadCache)  # the running job's kept answers


async def get_context(request: Request) -> Context:
    return request.app.state.ctx


# Declares the bearer scheme (and each route's scope) in the OpenAPI document; the token itself is
# checked by ``authorize``, which also answers a missing or malformed header.
bearer = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="An API token from the settings. Scopes: read (every GET and the offline routes), "
    "operate (creating, pausing, resuming and cancelling jobs), admin (the audit log; implies all).",
)


async def _caller(
    request: Request,
    security_scopes: SecurityScopes,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)],
) -> str:
    settings = request.app.state.ctx.settings
    who = ANONYMOUS
    for scope in security_scopes.scopes or ["admin"]:  # every scope declared on the way; none: fail closed
        who = authorize(settings, request, scope)
    return who


Ctx = Annotated[Context, Depends(get_context)]
Reader = Annotated[str, Security(_caller, scopes=["read"])]
Operator = Annotated[str, Security(_caller, scopes=["operate"])]
Admin = Annotated[str, Security(_caller, scopes=["admin"])]
