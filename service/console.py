"""The ``arcpose`` console script: one parser over the command groups of both front doors.

The command line's groups live in :mod:`service.cli`; ``serve`` and ``openapi`` are the API's
(:mod:`service.api.serve`). This module only assembles them, so neither front door imports the other.
A command loads its own group only; ``arcpose --help`` loads the parsers of all, and no numpy.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence

from service.errors import FileInputError, UsageError

EXIT_INPUT = 2


def _offline_files(sub: argparse._SubParsersAction) -> None:
    from service.cli import offline

    offline.register_files(sub)


def _demo(sub: argparse._SubParsersAction) -> None:
    from service.cli import demo

    demo.register(sub)


def _plan(sub: argparse._SubParsersAction) -> None:
    from service.cli import offline

    offline.register_plan(sub)


def _serve(sub: argparse._SubParsersAction) -> None:
    from service.api import serve

    serve.register(sub)


def _example(sub: argparse._SubParsersAction) -> None:
    from service.cli import offline

    offline.register_example(sub)


def _robot(sub: argparse._SubParsersAction) -> None:
    from service.cli import robot

    robot.register(sub)


def _tracker(sub: argparse._SubParsersAction) -> None:
    from service.cli import tracker

    tracker.register(sub)


def _worker(sub: argparse._SubParsersAction) -> None:
    from service.cli import worker

    worker.register(sub)


def _export(sub: argparse._SubParsersAction) -> None:
    from service.cli import export

    export.register(sub)


def _filter(sub: argparse._SubParsersAction) -> None:
    from service.cli import filter as filter_cmd

    filter_cmd.register(sub)


def _iso9283(sub: argparse._SubParsersAction) -> None:
    from service.cli import iso9283

    iso9283.register(sub)


# The command groups in the order ``arcpose --help`` lists them, each with the commands it adds: a
# command line names one, and only its group is loaded (tests/test_cli_startup.py checks the names).
GROUPS: tuple[tuple[tuple[str, ...], Callable[[argparse._SubParsersAction], None]], ...] = (
    (("fit", "calibrate", "predict"), _offline_files),
    (("demo",), _demo),
    (("plan",), _plan),
    (("serve", "openapi"), _serve),
    (("worker",), _worker),
    (("example",), _example),
    (("robot",), _robot),
    (("tracker", "emulate"), _tracker),
    (("export", "check"), _export),
    (("filter",), _filter),
    (("iso9283",), _iso9283),
)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of ``command``'s group alone (the others are not loaded)."""
    p = argparse.ArgumentParser(prog="arcpose", description="Full-pose robot calibration (circle-point method).")
    sub = p.add_subparsers(dest="command", required=True)
    known = any(command in names for names, _ in GROUPS)
    for names, register in GROUPS:
        if not known or command in names:
            register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    args = build_parser(command).parse_args(argv)
    if getattr(args, "sigma", None) is not None and not (math.isfinite(args.sigma) and args.sigma > 0):
        print("arcpose: error: --sigma must be a positive number of mm", file=sys.stderr)
        return EXIT_INPUT
    if not (math.isfinite(getattr(args, "joint_noise", 0.0)) and getattr(args, "joint_noise", 0.0) >= 0):
        print("arcpose: error: --joint-noise must be a non-negative number of degrees", file=sys.stderr)
        return EXIT_INPUT
    try:
        return args.func(args)
    except FileInputError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except UsageError as exc:
        print(f"arcpose: error: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
