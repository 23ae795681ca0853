"""A job's CPU-heavy work (planning, identification, reports) runs in low-priority threads
(service/background.py), so that it leaves the CPU to the robot's loop and the API."""

from __future__ import annotations

import asyncio
import os
import sys
import threading

import pytest
from test_sequencer import _engine

from service.background import BACKGROUND_NICE, in_background, thread_nice, thread_policy
from service.sequencer.engine import MIN_CALIBRATION_SWEEPS, Engine, JobState

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="threads have nice values of their own on Linux only")


def test_background_work_runs_at_low_priority_and_leaves_the_caller_alone():
    def where() -> tuple[int | None, int | None, int]:
        return thread_nice(), thread_policy(), threading.get_native_id()

    before = thread_nice(), thread_policy()
    nice, policy, tid = asyncio.run(in_background(where))
    assert nice == BACKGROUND_NICE and policy == os.SCHED_IDLE and tid != threading.get_native_id()
    assert (thread_nice(), thread_policy()) == before == (before[0], os.SCHED_OTHER)


def test_background_work_passes_its_exception_on():
    def fail() -> None:
        raise ValueError("no")

    with pytest.raises(ValueError, match="no"):
        asyncio.run(in_background(fail))


def test_the_engine_identifies_in_a_background_thread():
    seen: list[int | None] = []

    class Watched(Engine):
        def _identify(self, sweeps):
            seen.append((thread_nice(), thread_policy()))
            return super()._identify(sweeps)

    eng, _, _ = _engine(count=MIN_CALIBRATION_SWEEPS, identify=True)
    eng.__class__ = Watched
    res = asyncio.run(eng.run())
    assert res.state == JobState.SUCCEEDED, res.error
    assert seen == [(BACKGROUND_NICE, os.SCHED_IDLE)]
