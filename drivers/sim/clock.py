"""The simulated cell's clock: simulated seconds run ``time_scale`` times faster than real time.

Every part of the simulated cell (robot motion, camera exposure, heartbeats) reads the same
:class:`SimClock`, so a test can run a 2 s robot move in 0.05 s of wall time with
``time_scale=40`` while every duration the cell reports is still in simulated seconds.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


class SimClock:
    """Simulated time in seconds since the clock was created.

    ``now() = (monotonic() - start) * time_scale``. ``time_scale`` > 0; 1.0 is real time.
    ``monotonic`` may be replaced (tests) by any non-decreasing function returning seconds.
    """

    def __init__(
        self, time_scale: float = 1.0, monotonic: Callable[[], float] = time.monotonic
    ) -> None:
        if not time_scale > 0.0 or time_scale != time_scale or time_scale == float("inf"):
            raise ValueError(f"time_scale must be a finite number > 0, got {time_scale}")
        self._time_scale = float(time_scale)
        self._monotonic = monotonic
        self._start = monotonic()

    @property
    def time_scale(self) -> float:
        """Simulated seconds per real second."""
        return self._time_scale

    def now(self) -> float:
        """Simulated seconds since the clock was created."""
        return (self._monotonic() - self._start) * self._time_scale

    def real_now(self) -> float:
        """Real (wall-clock, monotonic) seconds of the clock's source: what comm timeouts
        count in (a link is real time, whatever the simulation's speed)."""
        return self._monotonic()

    def to_real(self, sim_seconds: float) -> float:
        """Real (wall-clock) seconds that ``sim_seconds`` simulated seconds take."""
        return max(0.0, sim_seconds) / self._time_scale

    def to_sim(self, real_seconds: float) -> float:
        """Simulated seconds that pass during ``real_seconds`` real seconds."""
        return max(0.0, real_seconds) * self._time_scale

    async def sleep(self, sim_seconds: float) -> None:
        """Sleep for ``sim_seconds`` simulated seconds (``sim_seconds / time_scale`` real)."""
        await asyncio.sleep(self.to_real(sim_seconds))

    def __repr__(self) -> str:
        return f"SimClock(time_scale={self._time_scale:g}, now={self.now():.3f} s)"
