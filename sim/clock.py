"""The simulated clock that a robot and a tracker of one cell share."""

from __future__ import annotations

import asyncio
import math


class SimClock:
    """Simulated seconds since the cell started, plus how to spend them in real time.

    ``real_time_factor`` is simulated seconds per real second: ``None`` (the default) is
    instant, 1.0 is real time, 10.0 ten times faster. Devices call :meth:`spend` for everything
    that takes time; with the instant clock it only adds to :attr:`now_s`. The devices of a cell
    are used one after the other, so the clock adds up their busy times.
    """

    def __init__(self, real_time_factor: float | None = None) -> None:
        if real_time_factor is not None and not (math.isfinite(real_time_factor) and real_time_factor > 0):
            raise ValueError(f"real_time_factor must be None or finite and above 0, got {real_time_factor}")
        self.real_time_factor = real_time_factor
        self.now_s = 0.0

    @property
    def instant(self) -> bool:
        return self.real_time_factor is None

    def advance(self, dt_s: float) -> None:
        self.now_s += max(0.0, float(dt_s))

    async def spend(self, dt_s: float) -> None:
        """Take ``dt_s`` simulated seconds: sleep ``dt_s / real_time_factor`` unless instant.

        If the sleep is cancelled, only the part that really elapsed is added to the clock.
        """
        if self.instant or dt_s <= 0:
            self.advance(dt_s)
            return
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        try:
            await asyncio.sleep(dt_s / self.real_time_factor)
        finally:
            self.advance(min(dt_s, (loop.time() - t0) * self.real_time_factor))

    def real_to_sim(self, real_s: float) -> float:
        return 0.0 if self.instant else real_s * self.real_time_factor
