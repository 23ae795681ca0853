"""CPU-heavy work of a job that nothing waits on in real time: planning, identification, the
report and the ISO 9283 analysis. It runs in threads of its own at a low CPU priority, so that
it takes only the CPU that the robot's loop, the API and the stop path leave.

On Linux a thread has a scheduling policy and a nice value of its own (each thread is a task of
the scheduler): these threads take the ``SCHED_IDLE`` policy at their start, which runs them only
on a CPU that no normal thread wants. (A nice value alone still gives a nice-10 thread about a
tenth of a CPU that the API wants: the kernel weighs nice 10 at 110 against nice 0 at 1024.)
Entering it needs no privilege. They also take ``BACKGROUND_NICE``, below the worker's own
priority (nice -5 by default) and the API's (0), which is what they keep where ``SCHED_IDLE`` is
refused. Elsewhere they keep the process's priority. A CPU that stays saturated by normal work
delays them: their work waits, nothing else does.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")

BACKGROUND_NICE = 10  # nice value of the background threads (the API's process: 0; the worker: -5)
THREADS = 2  # at most this many at once (one cell runs one job; tests run several apps)

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def thread_nice() -> int | None:
    """The calling thread's own nice value (Linux), or None where threads have none of their own."""
    try:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    except (OSError, AttributeError):
        return None


def thread_policy() -> int | None:
    """The calling thread's scheduling policy (``os.SCHED_*``), or None where there is none to read."""
    try:
        return os.sched_getscheduler(0)
    except (OSError, AttributeError):
        return None


def _lower_priority() -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)
    except (OSError, AttributeError) as exc:  # not Linux, or a sandbox that refuses it
        log.info("background thread keeps the process's priority: %s", exc)
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # 0: the calling thread (Linux)
    except (OSError, AttributeError) as exc:
        log.info("background thread keeps the normal policy (nice %d): %s", BACKGROUND_NICE, exc)


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(THREADS, thread_name_prefix="background", initializer=_lower_priority)
        return _pool


async def in_background(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)`` in a low-priority background thread; its result or its exception."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(_executor(), functools.partial(fn, *args, **kwargs))
