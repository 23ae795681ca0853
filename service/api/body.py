"""Request bodies: read after the caller is authenticated, and parsed off the event loop.

A route takes its body as ``JsonBody(Model)`` (or ``JsonBody()`` for any JSON object). The body
is parsed and validated by pydantic from the raw bytes: unknown fields are refused by the models
(``extra="forbid"``), NaN and infinities by their number fields, nesting deeper than the JSON
parser's limit is a 422. Bodies up to ``INLINE_BYTES`` are parsed in a worker thread; larger ones
in a worker process, so that a 16 MiB body holds neither the event loop nor the interpreter lock
of the process that serves pause, cancel and health (a parse in C holds the lock for as long as
it runs: about 1 s for 16 MB). The worker runs at a lower CPU priority (``PARSER_NICE``): on a
loaded machine a stream of large bodies waits for the CPU, not the API's controls.
"""

from __future__ import annotations

import asyncio
import importlib
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from functools import cache
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, TypeAdapter, ValidationError

from service.api.problems import Problem

INLINE_BYTES = 1 << 20  # bodies up to 1 MiB are parsed in a thread of the API's process
PARSER_NICE = 10  # the parser process yields the CPU to the API's process (pause, cancel, health) and the job
PARENT_POLL_S = 1.0  # how often the parser process checks that the API's process is alive (s)
MAX_ERRORS = 20  # validation errors reported per request
ANY_OBJECT = "json"  # the target of JsonBody(): a JSON object of any content

_pool: ProcessPoolExecutor | None = None
_pool_lock = threading.Lock()


def _target(model: type[BaseModel] | None) -> str:
    return ANY_OBJECT if model is None else f"{model.__module__}:{model.__qualname__}"


@cache
def _adapter(target: str) -> TypeAdapter:
    if target == ANY_OBJECT:
        return TypeAdapter(dict[str, Any])
    module, _, name = target.partition(":")
    return TypeAdapter(getattr(importlib.import_module(module), name))


def _loc_tags(target: str) -> frozenset[str]:
    """The tags of a tagged-union body (``LOC_TAGS`` of its model): pydantic puts the tag of the member a body was
    validated as at the front of each error's location, which names no field of the body."""
    if target == ANY_OBJECT:
        return frozenset()
    module, _, name = target.partition(":")
    return frozenset(getattr(getattr(importlib.import_module(module), name), "LOC_TAGS", ()))


def parse(target: str, raw: bytes) -> tuple[bool, Any]:
    """(True, the validated value) or (False, [(loc, msg, type), ...]); runs in any thread or process."""
    try:
        return True, _adapter(target).validate_json(raw)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False, include_context=False)
        tags = _loc_tags(target)
        out = []
        for e in errors[:MAX_ERRORS]:
            loc = tuple(e["loc"])
            out.append((loc[1:] if loc and loc[0] in tags else loc, e["msg"], e["type"]))
        return False, out


def _parser_started(nice: int, parent: int) -> None:
    """In the parser process: lower its priority, and end it when the API's process is gone (a
    server killed with SIGKILL would otherwise leave it behind)."""
    os.nice(nice)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _process_pool() -> ProcessPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_parser_started,
                initargs=(PARSER_NICE, os.getpid()),
            )
        return _pool


def shutdown_parser() -> None:
    """Stop the parser process, if one was started (the server's shutdown)."""
    global _pool
    with _pool_lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def _drop_pool(broken: ProcessPoolExecutor) -> None:
    global _pool
    with _pool_lock:
        if _pool is broken:
            _pool = None
    broken.shutdown(wait=False, cancel_futures=True)


async def parse_off_loop(target: str, raw: bytes) -> tuple[bool, Any]:
    """:func:`parse` in a thread (small bodies) or in the worker process (large ones)."""
    if len(raw) <= INLINE_BYTES:
        return await run_in_threadpool(parse, target, raw)
    pool = _process_pool()
    try:
        return await asyncio.wrap_future(pool.submit(parse, target, raw))
    except BrokenProcessPool:  # the worker died (out of memory, killed): a fresh one next time
        _drop_pool(pool)
        raise Problem(422, "the body could not be parsed (the parser ran out of resources)") from None


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return True  # like FastAPI: a body without a type is read as JSON
    kind = content_type.split(";", 1)[0].strip().lower()
    return kind == "application/json" or (kind.startswith("application/") and kind.endswith("+json"))


def JsonBody(model: type[BaseModel] | None = None) -> Any:  # noqa: N802 - reads like a type in a signature
    """A dependency giving the request's JSON body validated as ``model`` (None: any object)."""
    target = _target(model)

    async def body(request: Request) -> Any:
        if not _is_json(request.headers.get("content-type")):
            raise Problem(415, "send the body as application/json")
        raw = await request.body()
        if not raw:
            raise RequestValidationError([{"loc": ("body",), "msg": "a JSON body is required", "type": "missing"}])
        ok, value = await parse_off_loop(target, raw)
        if not ok:
            raise RequestValidationError(
                [{"loc": ("body", *loc), "msg": msg, "type": kind} for loc, msg, kind in value]
            )
        return value

    body.__name__ = f"body_{target.rsplit(':', 1)[-1]}"
    return Depends(body)


def request_body(model: type[BaseModel] | None = None, description: str | None = None) -> dict[str, Any]:
    """``openapi_extra`` of a route taking ``JsonBody(model)``: its requestBody in the document
    (the model's schema is added to the components by ``problems.openapi``)."""
    schema: dict[str, Any] = {"type": "object"} if model is None else {"$ref": f"#/components/schemas/{model.__name__}"}
    body: dict[str, Any] = {"required": True, "content": {"application/json": {"schema": schema}}}
    if description:
        body["description"] = description
    if model is not None:
        BODY_MODELS[model.__name__] = model
    return {"requestBody": body}


BODY_MODELS: dict[str, type[BaseModel]] = {}  # models of JsonBody routes, for the OpenAPI components


AnyJson = Annotated[dict[str, Any], JsonBody()]  # a JSON object body, read as the docstring of JsonBody says
