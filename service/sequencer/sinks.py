"""Where the engine hands every measured point, fitted pose and state change as it goes."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Protocol


class Sink(Protocol):
    """Receives engine events; ``kind`` is one of point, pose, rejected, beam_break, skipped,
    state, result. It must not raise for a well-formed event."""

    def emit(self, kind: str, data: dict[str, Any]) -> None: ...


class JsonLinesSink:
    """Appends one JSON object per event to a file, flushed line by line (crash-safe)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("a", encoding="utf-8")

    def emit(self, kind: str, data: dict[str, Any]) -> None:
        self._f.write(json.dumps({"t": time.time(), "kind": kind, **data}, allow_nan=False) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class MemorySink:
    """Keeps events in a list (for tests and for callers that want them in-process)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def emit(self, kind: str, data: dict[str, Any]) -> None:
        self.events.append((kind, data))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.events]


class FanoutSink:
    """Sends every event to several sinks."""

    def __init__(self, *sinks: Sink) -> None:
        self.sinks = sinks

    def emit(self, kind: str, data: dict[str, Any]) -> None:
        for s in self.sinks:
            s.emit(kind, data)
