"""The ownership lease of the simulated controller (docs/robot-register-map.md, "Ownership").

One master at a time: a master writes a random session token (LEASE_TOKEN, non-zero) and a
lease time (LEASE_S); the controller grants the lease when nobody holds an unexpired one (or
renews it for the same token), and from then on runs MOVE and RESET_FAULT only from a command
write carrying the owner's token. STOP runs from anyone. The lease ends when it is not
renewed for LEASE_S, when the controller's comm watchdog trips (no HEARTBEAT_IN change for
COMM_TIMEOUT_S during a move: fault 20), or when the owner writes LEASE_S 0. Times are real
seconds (the field bus' time, like the comm watchdog's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: longest lease a master may ask for (s): a lease is renewed with every heartbeat, so a long
#: one only delays the release after a master vanished without a word
MAX_LEASE_S = 60.0


@dataclass
class Lease:
    """Who owns the controller: ``owner`` token (0: nobody), ``since`` / ``until`` real s."""

    owner: int = 0
    since: float = 0.0
    until: float = 0.0
    granted: int = 0  # leases granted to a new owner since power-on

    def expire(self, now: float) -> bool:
        """End the lease if it ran out; True if it did."""
        if self.owner != 0 and now > self.until:
            self.owner = 0
            return True
        return False

    def release(self) -> None:
        """End the lease now (the comm watchdog tripped: the master's link is gone)."""
        self.owner = 0

    def request(self, token: int, lease_s: float, now: float) -> bool:
        """A master's LEASE_S write with its ``token``: grant, renew or release (lease_s 0,
        the owner only). Returns True when ``token`` owns the lease afterwards; a new owner
        (the caller restarts the sequence numbers) shows as ``since == now``."""
        if token == 0 or not math.isfinite(lease_s) or lease_s < 0.0:
            return False
        if lease_s == 0.0:
            if token == self.owner:
                self.owner = 0
            return False
        if self.owner not in (0, token):
            return False
        if self.owner != token:
            self.owner, self.since = token, now
            self.granted += 1
        self.until = now + min(float(lease_s), MAX_LEASE_S)
        return True

    def owned_by(self, token: int) -> bool:
        return self.owner != 0 and token == self.owner

    def age_s(self, now: float) -> float:
        return now - self.since if self.owner else 0.0

    def left_s(self, now: float) -> float:
        return max(0.0, self.until - now) if self.owner else 0.0
