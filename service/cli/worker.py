"""``arcpose worker status|stop|shutdown``: the cell's worker process, reached on its local socket
(not over the network, and without the API: it works when the API is down)."""

from __future__ import annotations

import argparse

from service.errors import UsageError


def cmd_worker(args: argparse.Namespace) -> int:
    import asyncio
    import json

    from service.settings import load_settings
    from service.worker import protocol

    try:
        settings = load_settings(args.config)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc).splitlines()[0]) from None
    paths = protocol.paths_for(settings.data_dir, settings.cell)
    if not protocol.worker_alive(paths.lock):
        print(f"no worker is running for cell {settings.cell!r} (data folder {settings.data_dir})")
        return 1
    msg = {"op": args.action}
    if args.action == "stop":
        msg["reason"] = args.reason
    try:
        reply = asyncio.run(protocol.request(paths.socket, msg, timeout_s=args.timeout))
    except protocol.WorkerUnavailable as exc:
        print(f"error: {exc}")
        return 1
    print(json.dumps(reply.get("status", reply), indent=2))
    return 0 if reply.get("ok") else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``worker``."""
    p = sub.add_parser(
        "worker",
        help="the cell's worker process: status, stop the running job (the robot stops), or shut it down",
        description="Talk to the worker process that `arcpose serve` started for the cell of --config, on its "
        "local socket. It answers when the API is down: `stop` cancels the running job (the engine stops the "
        "robot, the job is left cancelled) and stops the robot; `shutdown` also ends the worker (the running "
        "job is left interrupted).",
    )
    p.add_argument("action", choices=("status", "stop", "shutdown"))
    p.add_argument("--config", help="the cell config (TOML) that `arcpose serve` was given")
    p.add_argument("--reason", default="stopped by the local arcpose command", help="recorded with the cancel")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the worker's answer")
    p.set_defaults(func=cmd_worker)
