"""Wire-protocol emulators that put the sim pair behind real device protocols.

``EMULATORS`` maps a name (``arcpose emulate NAME``) to an async ``serve(*, host, port, seed,
ready, **options)`` that runs that emulator until cancelled; ``ready(where)`` is called once it
listens. The emulator modules are imported only when one is run.

:class:`Faults` is a queue of one-shot faults that an emulator takes at its next request.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Fault:
    kind: str
    delay_s: float = 0.0


class Faults:
    """One-shot faults, taken in order: ``inject("delay", delay_s=2.0)``, then the emulator's
    ``take()`` returns it at its next request (or ``None`` when none is queued)."""

    def __init__(self, kinds: Sequence[str]) -> None:
        self.kinds = tuple(kinds)
        self._queue: deque[Fault] = deque()

    def inject(self, kind: str, *, delay_s: float = 1.0, times: int = 1) -> None:
        if kind not in self.kinds:
            raise ValueError(f"unknown fault {kind!r}; expected one of {self.kinds}")
        for _ in range(int(times)):
            self._queue.append(Fault(kind, float(delay_s)))

    def take(self) -> Fault | None:
        return self._queue.popleft() if self._queue else None

    def clear(self) -> None:
        self._queue.clear()

    def __len__(self) -> int:
        return len(self._queue)


async def _emscon(**kw: Any) -> None:
    from sim.emulators.emscon import serve

    await serve(**kw)


async def _geocom(**kw: Any) -> None:
    from sim.emulators.geocom import serve

    await serve(**kw)


async def _ur(**kw: Any) -> None:
    from sim.emulators.ur import serve

    await serve(**kw)


async def _modbus(**kw: Any) -> None:
    from sim.emulators.modbus import serve

    await serve(**kw)


EMULATORS: dict[str, Callable[..., Awaitable[None]]] = {
    "emscon": _emscon,
    "geocom": _geocom,
    "ur": _ur,
    "modbus": _modbus,
}
