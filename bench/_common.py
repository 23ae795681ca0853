"""Shared helpers of the benchmarks: paths, timing, memory, goal lines.

Every benchmark prints its figures as ratios against a named baseline measured in the same run,
and a goal line per figure. They never fail a test run; ``--check`` makes a script exit 1 when
a goal is missed, for use by hand or in a scheduled job.
"""

from __future__ import annotations

import resource
import statistics
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# The package, then the independent data generator tests/simdata.py, ahead of this folder (which
# sys.path[0] is when a bench runs as a script): bench/service.py must not shadow the package,
# also when PYTHONPATH names the root already.
for _p in (ROOT / "tests", ROOT):
    while str(_p) in sys.path:
        sys.path.remove(str(_p))
    sys.path.insert(0, str(_p))

MB = 1024.0 * 1024.0


def median_time(fn: Callable[[], Any], repeats: int = 7, warmup: int = 1) -> tuple[float, list[float]]:
    """Median wall time (s) of ``fn()`` over ``repeats`` runs, after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def traced_peak_mb(fn: Callable[[], Any]) -> float:
    """Peak of memory allocated through Python's allocators (numpy included) during ``fn()``, MB."""
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / MB


def maxrss_mb(who: int = resource.RUSAGE_SELF) -> float:
    """High-water resident set size of this process (or its waited-for children), MB (Linux: KiB)."""
    return resource.getrusage(who).ru_maxrss / 1024.0


class Goals:
    """Collects 'figure against goal' lines and whether each was met."""

    def __init__(self) -> None:
        self.missed: list[str] = []

    def check(self, label: str, value: float, goal: str, ok: bool) -> str:
        if not ok:
            self.missed.append(label)
        return f"{label}: {value:.3g} (goal {goal}) {'ok' if ok else 'MISSED'}"

    def finish(self, argv: list[str]) -> int:
        if self.missed:
            print(f"goals missed: {', '.join(self.missed)}")
        else:
            print("all goals met")
        return 1 if self.missed and "--check" in argv else 0


def conditions() -> str:
    """The machine's conditions for a bench's first line: CPUs, load average, Python."""
    import os

    avg = " ".join(f"{v:.1f}" for v in os.getloadavg())
    return f"conditions: {os.cpu_count()} CPUs, load average {avg}, python {sys.version.split()[0]}"
