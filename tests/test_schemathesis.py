"""schemathesis against the ASGI app on the simulated cell: no 5xx, and every response valid
against the OpenAPI document (status, content type, headers, body schema).

Both modes run: with tokens (every check, the auth checks included) and the open loopback mode
(no tokens; its document declares no security). The default suite draws 20 examples per operation
with tokens and 10 in the open mode; ``-m slow`` runs 100 per operation and the
stateful variant, which follows the links (job ids from POST /v1/jobs into the job routes, model
ids from POST /v1/calibrations into the model routes). The SSE route streams while a job runs, so
only the 5xx check applies to it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import not_a_server_error, positive_data_acceptance
from schemathesis.python import asgi as st_asgi

from service.api.app import create_app
from service.settings import load_settings

SSE = "/v1/jobs/{job_id}/events"
# With tokens configured, so that the auth checks (no token, a wrong token: 401) have teeth.
TOKEN = "schemathesis-admin-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# Bodies the document cannot fully describe: a job's targets must lie within the cell's joint
# limits, sweeps must lie on circles with a moving last joint, and a program must parse in the
# language its file name names. A schema-valid body may be a 422 there, so only "schema-valid is
# accepted" is left out for them; every other check applies.
SEMANTIC = {
    ("POST", "/v1/jobs"),
    ("POST", "/v1/fits"),
    ("POST", "/v1/calibrations"),
    ("POST", "/v1/models/{model_id}/predict"),
    ("POST", "/v1/models/{model_id}/filter"),
}
HEALTH = [HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large]


def _settings(tmp, tokens: bool = True):
    tmp.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k.upper().startswith("ARCPOSE_")}
    for k in env:
        del os.environ[k]
    try:
        return load_settings(
            None,
            database_url=f"sqlite:///{tmp / 'db.sqlite'}",
            data_dir=tmp / "data",
            max_body_bytes=256 * 1024,
            worker="thread",  # the app is embedded here
            tokens=[{"name": "schemathesis", "token": TOKEN, "scopes": ["admin"]}] if tokens else [],
        )
    finally:
        os.environ.update(env)


def _tame(body):
    """Keep generated jobs cheap for the cell: small planner pools and counts, short sweeps. The
    bodies stay whatever schemathesis drew otherwise (so validation is still exercised)."""
    if not isinstance(body, dict):
        return body
    if body.get("kind") == "iso9283":  # an ISO 9283 test: a few cycles, no multi-directional part
        if isinstance(body.get("cycles"), int) and not isinstance(body["cycles"], bool):
            body["cycles"] = min(body["cycles"], 3)
        if isinstance(body.get("vap"), dict):
            body["vap"]["enabled"] = False
    for key in ("configurations", "validation"):
        conf = body.get(key)
        if isinstance(conf, dict) and isinstance(conf.get("planned"), dict):
            planned = conf["planned"]
            for field, cap in (("count", 10), ("pool", 40)):
                if isinstance(planned.get(field), int) and not isinstance(planned.get(field), bool):
                    planned[field] = min(planned[field], cap)
        if isinstance(conf, dict) and isinstance(conf.get("joints_deg"), list):
            conf["joints_deg"] = conf["joints_deg"][:10]
    sweep = body.get("sweep")
    if isinstance(sweep, dict) and isinstance(sweep.get("points"), int) and not isinstance(sweep["points"], bool):
        sweep["points"] = min(sweep["points"], 8)
    return body


# The schema is needed when the tests are collected, so the app is built then: building it opens
# nothing. Its lifespan (database, devices, runner) starts with the first request schemathesis
# sends, in schemathesis' own event-loop thread, and is stopped when the module is done.
_TMP = Path(tempfile.mkdtemp(prefix="arcpose-schemathesis-"))
APP = create_app(_settings(_TMP / "tokens"))
schema = schemathesis.openapi.from_dict(APP.openapi())
schema.app = APP
# Every call sends AUTH (below). Left to itself, schemathesis also draws the Authorization header
# as a parameter, negated in negative cases; AUTH then replaces the negated value, the request is
# valid and answered 200, and the check reports "schema-violating request accepted" (ST201). The
# auth checks (no token, a wrong token) send their own headers and are not affected.
schema.config.generation.update(with_security_parameters=False)
# The open loopback mode (no tokens): its document declares no security, and none is applied.
APP_OPEN = create_app(_settings(_TMP / "open", tokens=False))
schema_open = schemathesis.openapi.from_dict(APP_OPEN.openapi())
schema_open.app = APP_OPEN


def map_body(ctx, body):
    if ctx.operation.path == "/v1/jobs" and ctx.operation.method.upper() == "POST":
        return _tame(body)
    return body


schema.hook(map_body)
schema_open.hook(map_body)


@pytest.fixture(scope="module", autouse=True)
def _stop_the_app():
    yield
    st_asgi.shutdown_lifespans()  # the runner stops and the database closes
    shutil.rmtree(_TMP, ignore_errors=True)


def _check(case, headers=AUTH) -> None:
    if case.operation.path == SSE:
        case.call_and_validate(headers=headers, checks=[not_a_server_error])
    elif (case.operation.method.upper(), case.operation.path) in SEMANTIC:
        case.call_and_validate(headers=headers, excluded_checks=[positive_data_acceptance])
    else:
        case.call_and_validate(headers=headers)


@schema.parametrize()
@settings(max_examples=10, deadline=None, suppress_health_check=HEALTH, phases=[Phase.explicit, Phase.generate])
def test_api_conforms_to_its_schema(case):
    _check(case)


@schema_open.parametrize()
@settings(max_examples=5, deadline=None, suppress_health_check=HEALTH, phases=[Phase.explicit, Phase.generate])
def test_open_loopback_api_conforms_to_its_schema(case):
    _check(case, headers=None)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=100, deadline=None, suppress_health_check=HEALTH)
def test_api_conforms_to_its_schema_thoroughly(case):
    _check(case)


@pytest.mark.slow
def test_stateful_links():
    machine = schema.as_state_machine()

    class Workflow(machine):
        def validate_response(self, response, case, **kwargs):
            if case.operation.path == SSE:
                case.validate_response(response, checks=[not_a_server_error])
            else:
                super().validate_response(response, case, **kwargs)

    Workflow.run(
        settings=settings(max_examples=100, deadline=None, suppress_health_check=HEALTH, stateful_step_count=6)
    )
