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


def _pts(starts: dict[str, float], per_sweep: int = 3, step: float = 0.1) -> list[dict]:
    from datetime import UTC, datetime

    return [
        {"sweep": s, "measured_at": datetime.fromtimestamp(t0 + k * step, UTC).isoformat()}
        for s, t0 in starts.items()
        for k in range(per_sweep)
    ]


def test_the_pace_compares_the_same_sweeps_and_moves_in_both_runs():
    # loaded: sweeps A-E start 2 s apart; unloaded: the same sweeps 1 s apart, then a long move to F
    loaded = _pts({"A": 100.0, "B": 102.0, "C": 104.0, "D": 106.0, "E": 108.0})
    unloaded = _pts({"A": 0.0, "B": 1.0, "C": 2.0, "D": 3.0, "E": 4.0, "F": 50.0})
    pace = load.paired_pace(loaded, unloaded, (101.0, 108.5))  # B->C, C->D and D->E lie inside
    assert pace["sweeps"] == 3 and pace["points"] == 9
    assert abs(pace["ratio"] - 2.0) < 1e-9  # E->F of the unloaded run is not in the loaded window
    assert abs(pace["loaded_s"] - 6.0 / 9) < 1e-9 and abs(pace["unloaded_s"] - 3.0 / 9) < 1e-9
