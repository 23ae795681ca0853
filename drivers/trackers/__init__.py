"""Tracker drivers, by the names a cell config uses: ``[tracker] driver = "emscon", url = "tcp://..."``.

============  ==========================================  =====================================
``emscon``    :class:`~drivers.trackers.emscon.EmsconTracker`  Leica laser trackers (emScon TCP,
                                                          port 700 by default)
``geocom``    :class:`~drivers.trackers.geocom.GeoComTracker`  Leica total / multi-stations
                                                          (serial, ``socket://`` or ``tcp://``)
============  ==========================================  =====================================

:func:`make_tracker` builds one from its name, URL and options. Closed-SDK trackers (Leica LMF,
FARO, API) plug in through :func:`register_tracker_driver` and :mod:`drivers.trackers.sdk`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers.interfaces import Tracker
from drivers.trackers.errors import TrackerCommandError, TrackerLinkLost, TrackerProtocolError

TrackerFactory = Callable[..., Tracker]


def _emscon(url: str, **options: Any) -> Tracker:
    from drivers.trackers.emscon import EmsconTracker

    return EmsconTracker(url, **options)


def _geocom(url: str, **options: Any) -> Tracker:
    from drivers.trackers.geocom import GeoComTracker

    return GeoComTracker(url, **options)


TRACKER_DRIVERS: dict[str, TrackerFactory] = {"emscon": _emscon, "geocom": _geocom}


def register_tracker_driver(name: str, factory: TrackerFactory) -> None:
    """Make ``factory(url, **options)`` available as driver ``name`` (it must not exist yet)."""
    if not name or not name.isidentifier():
        raise ValueError(f"driver name must be an identifier, got {name!r}")
    if name in TRACKER_DRIVERS:
        raise ValueError(f"tracker driver {name!r} is already registered")
    TRACKER_DRIVERS[name] = factory


def make_tracker(driver: str, url: str, **options: Any) -> Tracker:
    """A tracker driver, not yet connected. ``ValueError`` for an unknown driver or a bad URL."""
    try:
        factory = TRACKER_DRIVERS[driver]
    except KeyError:
        raise ValueError(f"unknown tracker driver {driver!r} (known: {', '.join(sorted(TRACKER_DRIVERS))})") from None
    return factory(url, **options)


__all__ = [
    "TRACKER_DRIVERS",
    "TrackerCommandError",
    "TrackerFactory",
    "TrackerLinkLost",
    "TrackerProtocolError",
    "make_tracker",
    "register_tracker_driver",
]
