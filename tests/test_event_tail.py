"""The running job's event tail in its wire form, and the notifier's answer (woken or timed out)."""

from __future__ import annotations

import asyncio
from typing import Any

from service.runner.events import EventTail, Notifier


class Encoder:
    """Counts its calls; encodes an event as its id and kind."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, event: dict[str, Any]) -> bytes:
        self.calls.append(event["id"])
        return f"{event['id']}:{event['kind']};".encode()


def _tail(base: int, ids: range) -> EventTail:
    tail = EventTail()
    tail.begin("j", base)
    for i in ids:
        tail.add("j", {"id": i, "kind": f"k{i}", "data": {}})
    return tail


def test_each_event_is_encoded_once_for_every_reader_and_joined_in_order() -> None:
    tail, enc = _tail(10, range(11, 15)), Encoder()
    assert tail.wire_after("j", 10, enc) == (b"11:k11;12:k12;13:k13;14:k14;", 14)
    assert tail.wire_after("j", 12, enc) == (b"13:k13;14:k14;", 14)  # a second reader, further on
    assert enc.calls == [11, 12, 13, 14]
    assert tail.wire_after("j", 14, enc) == (b"", 14)  # nothing new: its own last id back
    tail.add("j", {"id": 15, "kind": "k15", "data": {}})
    assert tail.wire_after("j", 14, enc) == (b"15:k15;", 15)
    assert enc.calls == [11, 12, 13, 14, 15]


def test_the_store_answers_what_the_tail_does_not_hold() -> None:
    tail, enc = _tail(10, range(11, 13)), Encoder()
    assert tail.wire_after("j", 9, enc) is None  # behind the tail's base
    assert tail.wire_after("other", 0, enc) is None  # a job not running here
    tail.end("j")
    assert tail.wire_after("j", 12, enc) is None
    assert enc.calls == []


def test_after_the_tail_drops_its_older_half_the_wire_forms_stay_with_their_events() -> None:
    tail, enc = EventTail(), Encoder()
    tail.MAX = 8
    tail.begin("j", 0)
    for i in range(1, 6):
        tail.add("j", {"id": i, "kind": f"k{i}", "data": {}})
    tail.wire_after("j", 0, enc)  # 1-5 encoded
    for i in range(6, 10):  # the ninth event cuts the older half (1-4)
        tail.add("j", {"id": i, "kind": f"k{i}", "data": {}})
    assert tail.wire_after("j", 3, enc) is None  # dropped: the store has them
    assert tail.wire_after("j", 4, enc) == (b"5:k5;6:k6;7:k7;8:k8;9:k9;", 9)
    assert enc.calls == [1, 2, 3, 4, 5, 6, 7, 8, 9]


def test_wait_says_whether_it_was_woken_or_timed_out() -> None:
    async def run() -> tuple[bool, bool]:
        n = Notifier()
        timed_out = await n.wait("j", 0.05)
        waiter = asyncio.ensure_future(n.wait("j", 5.0))
        await asyncio.sleep(0.01)
        n.notify("j")
        return timed_out, await asyncio.wait_for(waiter, 1.0)

    assert asyncio.run(run()) == (False, True)
