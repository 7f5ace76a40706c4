"""The controller's HEARTBEAT as a master sees it through its status polls (both drivers).

A master reads the controller's HEARTBEAT (a counter it advances every heartbeat period) on
every poll. Two questions are answered from those reads alone, in the master's real seconds:

* **Frozen?** The value has not changed for longer than the timeout. A value first read after
  a gap in the polls may have appeared any time since the previous read, so it counts as seen
  from then - but no earlier than half a timeout back, which a live controller (a period of a
  third of the timeout at most, the documented rule) always changes within: no false alarm.
* **Alive now?** A change proves the controller was alive at the *previous* read (it changed
  after it). A MOVE goes only to a controller proven alive within half a timeout; after a
  connect or a quiet spell the master polls until it sees a change (at most one heartbeat
  period for a live controller). So a controller frozen before this master looked (another
  master's move froze it, or the daemon restarted) gets no move, and a frozen one is reported
  within the timeout of the freeze plus one poll.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HeartbeatWatch:
    """What the polls have seen of the controller's HEARTBEAT (times: real s, any clock)."""

    value: int | None = None  # the last value read
    since: float = 0.0  # when that value may have appeared at the earliest
    polled_at: float | None = None  # the last read
    alive_at: float | None = None  # the controller was last proven alive then

    def reset(self) -> None:
        """A new link: nothing seen yet."""
        self.value, self.since, self.polled_at, self.alive_at = None, 0.0, None, None

    def seen(self, value: int, now: float, timeout_s: float) -> float | None:
        """Record one read of HEARTBEAT; returns how long it has stayed put when that is
        longer than ``timeout_s`` (a frozen controller), else None."""
        previous = self.polled_at
        self.polled_at = now
        if self.value is None or value != self.value:
            if self.value is not None and previous is not None:
                self.alive_at = previous
                self.since = max(previous, now - timeout_s / 2.0)
            else:
                self.since = now
            self.value = value
            return None
        stayed = now - self.since
        return stayed if stayed > timeout_s else None

    def alive(self, now: float, timeout_s: float) -> bool:
        """Proven alive within half a timeout of ``now``."""
        return self.alive_at is not None and now - self.alive_at <= timeout_s / 2.0
