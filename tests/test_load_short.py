"""A shortened load run for the default suite (the full 60 s run is bench/load.py): mixed GETs from
several clients plus SSE subscribers against a real server while a simulated job runs, loopback
only and bounded in time. It checks the counts (zero errors, every subscriber served), not timings:
the per-point timing goal is measured by the bench on an otherwise idle machine."""

from __future__ import annotations

import sys
from pathlib import Path

# After the package: bench/service.py must not shadow it (spawned children inherit the path).
sys.path.append(str(Path(__file__).resolve().parents[1] / "bench"))

import load  # noqa: E402  (bench/load.py)


def test_short_load_has_no_errors(tmp_path):
    f = load.part_load(tmp_path, seconds=4.0, rate=60.0, clients=6, sse=10, rtf=load.RTF)
    assert f["errors"] == 0, f["error_examples"]
    assert f["sse_errors"] == 0, f["sse_error_examples"]
    assert f["sse_connected"] == 10 and f["sse_events"] > 0
    assert f["answered"] >= 0.8 * f["requests"] and f["requests"] > 100
    assert f["job_route_answered"] > 0 and f["job_route_p99_ms"] > 0
    b = load.part_baseline(tmp_path, f["job_doc"], seconds=1.5, rate=60.0, clients=6)  # the bare app
    assert b["errors"] == 0 and b["answered"] >= 0.8 * b["requests"] > 50
