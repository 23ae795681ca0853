"""``arcpose serve`` and ``arcpose openapi``: the API's own commands (the console registers them)."""

from __future__ import annotations

import argparse

from service.errors import UsageError


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.settings import UnsafeSettings, check_safe, load_settings

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    try:
        settings = load_settings(args.config, **overrides)
        check_safe(settings)
    except (FileNotFoundError, UnsafeSettings, ValueError) as exc:
        raise UsageError(str(exc).splitlines()[0]) from None
    worker_pid = None
    if settings.worker == "process":  # before anything starts a thread: the worker is forked
        from service.worker.process import fork_worker

        worker_pid = fork_worker(settings)
    app = create_app(settings, worker_pid)
    print(
        f"arcpose serving cell {settings.cell!r} on http://{settings.host}:{settings.port} "
        f"({'simulated cell' if settings.simulated else 'real devices'}, database {settings.database_url})"
    )
    from service.api.server import StoppingServer

    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=args.log_level, timeout_graceful_shutdown=10
    )
    StoppingServer(config).run()
    return 0


def openapi_document() -> dict:
    """The app's OpenAPI document as a deployment with tokens serves it, for the default cell (the
    ha06's limits); built from the defaults alone, whatever ``ARCPOSE_*`` variables say (a public
    bind, say); no devices are touched. An open loopback instance serves it without security."""
    from pydantic import SecretStr

    from service.api.app import create_app
    from service.settings import Settings, TokenSettings

    token = TokenSettings.model_construct(name="document", token=SecretStr("-" * 16), scopes=["admin"])
    return create_app(Settings.model_construct(tokens=[token])).openapi()


def cmd_openapi(args: argparse.Namespace) -> int:
    from service import formats

    formats.write_json(args.output, openapi_document())
    print(f"wrote {args.output}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``serve`` and ``openapi``."""
    sv = sub.add_parser("serve", help="run the REST service for one cell")
    sv.add_argument("--config", help="cell config (TOML); then ARCPOSE_* environment variables")
    sv.add_argument("--host", help="bind address (default 127.0.0.1)")
    sv.add_argument("--port", type=int, help="port (default 8000)")
    sv.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    sv.set_defaults(func=cmd_serve)

    oa = sub.add_parser("openapi", help="export the service's OpenAPI document")
    oa.add_argument(
        "-o", "--output", default="openapi/openapi.json", help="file to write (default openapi/openapi.json)"
    )
    oa.set_defaults(func=cmd_openapi)
