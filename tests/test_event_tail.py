"""The running job's event tail in its wire form, and the notifier's answer (woken or timed out)."""

from __future__ import annotations

import asyncio
import gc
import weakref

from service.runner.events import EventTail, Notifier, sse_wire


class Event(dict):
    """An event that a weak reference can watch (a plain dict cannot be)."""


def _event(i: int) -> Event:
    return Event(id=i, kind=f"k{i}", data={"n": i, "xyz_mm": [1.0, 2.0, 3.0]})


def _tail(base: int, ids: range) -> EventTail:
    tail = EventTail()
    tail.begin("j", base)
    for i in ids:
        tail.add("j", _event(i))
    return tail


def test_the_events_past_a_readers_last_id_come_in_their_wire_form_joined_in_order() -> None:
    tail = _tail(10, range(11, 15))
    assert tail.wire_after("j", 10) == (b"".join(sse_wire(_event(i)) for i in range(11, 15)), 14)
    assert tail.wire_after("j", 12) == (sse_wire(_event(13)) + sse_wire(_event(14)), 14)  # a reader further on
    assert tail.wire_after("j", 14) == (b"", 14)  # nothing new: its own last id back
    tail.add("j", _event(15))
    assert tail.wire_after("j", 14) == (sse_wire(_event(15)), 15)
    assert sse_wire(_event(15)) == b'id: 15\nevent: k15\ndata: {"n": 15, "xyz_mm": [1.0, 2.0, 3.0]}\n\n'


def test_the_tail_keeps_the_bytes_and_not_the_events_objects() -> None:
    tail = EventTail()
    tail.begin("j", 0)
    ev = _event(1)
    watch = weakref.ref(ev)
    tail.add("j", ev)
    del ev
    gc.collect()
    assert watch() is None  # nothing of it for a garbage collection to walk
    assert tail.wire_after("j", 0) == (sse_wire(_event(1)), 1)


def test_the_store_answers_what_the_tail_does_not_hold() -> None:
    tail = _tail(10, range(11, 13))
    assert tail.wire_after("j", 9) is None  # behind the tail's base
    assert tail.wire_after("other", 0) is None  # a job not running here
    tail.add("other", _event(99))  # a job without a tail keeps nothing
    assert tail.wire_after("other", 0) is None
    tail.end("j")
    assert tail.wire_after("j", 12) is None


def test_after_the_tail_drops_its_older_half_it_keeps_the_rest_in_order() -> None:
    tail = EventTail()
    tail.MAX = 8
    tail.begin("j", 0)
    for i in range(1, 10):  # the ninth event cuts the older half (1-4)
        tail.add("j", _event(i))
    assert tail.wire_after("j", 3) is None  # dropped: the store has them
    assert tail.wire_after("j", 4) == (b"".join(sse_wire(_event(i)) for i in range(5, 10)), 9)


def test_wait_says_whether_it_was_woken_or_timed_out() -> None:
    async def run() -> tuple[bool, bool]:
        n = Notifier()
        timed_out = await n.wait("j", 0.05)
        waiter = asyncio.ensure_future(n.wait("j", 5.0))
        await asyncio.sleep(0.01)
        n.notify("j")
        return timed_out, await asyncio.wait_for(waiter, 1.0)

    assert asyncio.run(run()) == (False, True)


def test_an_event_json_cannot_hold_ends_the_tail_and_never_raises_into_the_job() -> None:
    tail = _tail(0, range(1, 3))
    tail.add("j", Event(id=3, kind="point", data={"x": float("nan")}))  # the sink's call after a commit
    assert not tail.active("j") and tail.wire_after("j", 2) is None  # its readers go to the store
