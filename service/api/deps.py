"""What routes depend on: the app context and the caller, as typed aliases."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request

from service.api.security import authorize
from service.devices import Cell
from service.jobs import CellRunner
from service.settings import Settings
from service.store import Store


@dataclass
class Context:
    settings: Settings
    store: Store
    cell: Cell
    runner: CellRunner
    metrics: Any


def get_context(request: Request) -> Context:
    return request.app.state.ctx


def _reader(request: Request) -> str:
    return authorize(request.app.state.ctx.settings, request, "read")


def _operator(request: Request) -> str:
    return authorize(request.app.state.ctx.settings, request, "operate")


def _admin(request: Request) -> str:
    return authorize(request.app.state.ctx.settings, request, "admin")


Ctx = Annotated[Context, Depends(get_context)]
Reader = Annotated[str, Depends(_reader)]
Operator = Annotated[str, Depends(_operator)]
Admin = Annotated[str, Depends(_admin)]
