"""The seam for trackers that only speak through a closed vendor SDK (Leica LMF, FARO, API ...).

Those SDKs are .NET assemblies, COM servers or C++ libraries, licensed per installation, and
their calls block. arcpose ships no driver for them. To add one, write a small class that
satisfies :class:`PointSource` with the vendor's calls (typically through pythonnet or comtypes,
in a package of your own), wrap it in :class:`SdkTracker`, and register a factory so that a cell
config can name it::

    from drivers.trackers import register_tracker_driver
    from drivers.trackers.sdk import SdkTracker

    class LmfSource:                       # your code, against your licensed SDK
        def open(self): ...                # connect, set units to mm, pick the reflector
        def close(self): ...
        def measure(self):                 # -> (x_mm, y_mm, z_mm, sigma_mm or None)
            ...                            # raise SdkBeamBroken / SdkNotReady on those states

    register_tracker_driver("lmf", lambda url, **opts: SdkTracker(LmfSource(url, **opts), name="lmf"))

:class:`SdkTracker` does the rest of the :class:`drivers.interfaces.Tracker` contract: every
call runs on one dedicated thread (COM objects and most vendor SDKs want all calls from the
thread that made them), is bounded by :func:`drivers.timeouts.with_timeout`, and maps the SDK's
failures to the typed errors. A call that times out keeps running on that thread; the next call
queues behind it.
"""

from __future__ import annotations

import asyncio
import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol, runtime_checkable

from drivers.errors import BeamBroken, MeasurementTimeout, NotReady, TrackerTimeout
from drivers.interfaces import Measurement, TrackerState
from drivers.timeouts import check_timeout, with_timeout
from drivers.trackers.errors import TrackerProtocolError


class SdkBeamBroken(Exception):
    """Raise from :meth:`PointSource.measure` when the SDK reports no reflector in the beam."""


class SdkNotReady(Exception):
    """Raise from :meth:`PointSource.measure` when the instrument cannot measure now."""


@runtime_checkable
class PointSource(Protocol):
    """What a vendor-SDK wrapper provides: blocking calls, millimetres, the instrument frame."""

    def open(self) -> None:
        """Connect and configure (units mm, Cartesian coordinates, the reflector)."""
        ...

    def close(self) -> None: ...

    def measure(self) -> tuple[float, float, float, float | None]:
        """One stationary point: ``(x_mm, y_mm, z_mm, sigma_mm or None)``."""
        ...


class SdkTracker:
    """A :class:`drivers.interfaces.Tracker` around a blocking :class:`PointSource`."""

    def __init__(self, source: PointSource, name: str = "sdk") -> None:
        self.source = source
        self.name = name
        self._executor: ThreadPoolExecutor | None = None
        self._busy = False
        self._state = TrackerState.DISCONNECTED

    @property
    def state(self) -> TrackerState:
        return TrackerState.BUSY if self._busy else self._state

    async def _call(self, fn, *args):
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"arcpose-{self.name}")
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    async def connect(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        await with_timeout(self._call(self.source.open), timeout_s, TrackerTimeout, f"{self.name} connect")
        self._state = TrackerState.READY

    async def close(self, timeout_s: float) -> None:
        check_timeout(timeout_s)
        self._state = TrackerState.DISCONNECTED
        if self._executor is None:
            return
        try:
            await with_timeout(self._call(self.source.close), timeout_s, TrackerTimeout, f"{self.name} close")
        finally:
            executor, self._executor = self._executor, None
            executor.shutdown(wait=False)

    async def measure(self, timeout_s: float) -> Measurement:
        check_timeout(timeout_s)
        if self._state is TrackerState.DISCONNECTED:
            raise NotReady(f"{self.name} tracker is not connected")
        if self._busy:
            raise NotReady(f"{self.name} tracker is busy with another measurement")
        self._busy = True
        try:
            try:
                x, y, z, sigma = await with_timeout(
                    self._call(self.source.measure), timeout_s, MeasurementTimeout, f"{self.name} measure"
                )
            except SdkBeamBroken as exc:
                self._state = TrackerState.BEAM_BROKEN
                raise BeamBroken(f"{self.name}: {exc}") from exc
            except SdkNotReady as exc:
                self._state = TrackerState.NOT_READY
                raise NotReady(f"{self.name}: {exc}") from exc
            xyz = (float(x), float(y), float(z))
            if not all(math.isfinite(v) for v in xyz):
                raise TrackerProtocolError(f"{self.name}: non-finite point {xyz}")
            self._state = TrackerState.READY
            return Measurement(
                xyz_mm=xyz, timestamp_s=time.monotonic(), sigma_mm=None if sigma is None else float(sigma)
            )
        finally:
            self._busy = False
