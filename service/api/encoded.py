"""Responses serialized once, by their own pydantic model.

A route that returns a model lets FastAPI dump it to a dict, validate that dict against the
``response_model`` again and serialize it: three passes over the data. The hot read routes
(a job, the job list, points, poses, the cell, the robots) build their model, which validates
it, and return it encoded here: one pass (``bench/api_cost.py`` measures what it saves). The
route keeps its ``response_model`` for the OpenAPI document.
"""

from __future__ import annotations

from fastapi.responses import Response
from pydantic import BaseModel


def encode(model: BaseModel) -> bytes:
    """``model`` as JSON, by its field aliases (as FastAPI would write it)."""
    return model.model_dump_json(by_alias=True).encode()


def encoded(model: BaseModel) -> Response:
    """``model`` as a 200 JSON response."""
    return Response(encode(model), media_type="application/json")
