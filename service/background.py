"""CPU-heavy work of a job that nothing waits on in real time: planning, identification, the
report and the ISO 9283 analysis. It runs in threads of its own at a low CPU priority, so that
it takes only the CPU that the robot's loop, the API and the stop path leave.

On Linux a thread has a nice value of its own (each thread is a task of the scheduler): these
threads take ``BACKGROUND_NICE`` at their start, below the worker's own priority (nice -5 by
default) and the API's (0). Raising a nice value needs no privilege. Elsewhere they keep the
process's priority.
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


def _lower_priority() -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)
    except (OSError, AttributeError) as exc:  # not Linux, or a sandbox that refuses it
        log.info("background thread keeps the process's priority: %s", exc)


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
