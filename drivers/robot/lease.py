"""The master's side of the controller's ownership lease (docs/robot-register-map.md,
"Ownership"), shared by the Modbus drivers and the in-process simulated one.

A driver takes the lease at connect with a random session token, renews it with every
HEARTBEAT_IN write, writes the token with every command, releases it at close, and checks
LEASE_OWNER on every status poll: another token there is RobotOwnedElsewhere (210), an
expired lease taken again (its LEASE_AGE_S restarted) means the controller restarted the
sequence numbers, so the driver does too.
"""

from __future__ import annotations

import secrets

from pivotd.errors import RobotOwnedElsewhere


def new_token() -> int:
    """A random non-zero 32-bit session token."""
    return secrets.randbits(32) or 1


class LeaseHolder:
    """What a driver knows about its lease: ``token`` (0: none taken), ``lease_s``."""

    def __init__(self, robot: str, lease_s: float) -> None:
        self.robot = robot
        self.lease_s = float(lease_s)
        self.token = 0
        self._age = -1.0

    @property
    def enabled(self) -> bool:
        return self.lease_s > 0.0

    def start(self) -> int:
        """The token to ask for the lease with at connect: a new one, or the one this driver
        already holds (a reconnect of the same master renews its own lease)."""
        if self.token == 0:
            self.token = new_token()
        self._age = -1.0
        return self.token

    def owned_elsewhere(self, owner: int, age_s: float, where: str = "") -> RobotOwnedElsewhere:
        place = f" at {where}" if where else ""
        return RobotOwnedElsewhere(
            f"robot {self.robot!r}{place}: robot is owned by another master (token "
            f"{owner:#010x}, since {age_s:.1f} s); stop that master (another pivotd, a "
            "`pivotd robot` command on another host) or wait until its lease runs out")

    def check(self, owner: int, age_s: float, where: str = "") -> bool:
        """After a poll: raise RobotOwnedElsewhere if another token owns the controller;
        True when our lease was granted anew since the last check (the controller restarted
        the sequence numbers at 0), False otherwise (also when nobody owns it: the next
        renewal takes it again)."""
        if not self.enabled or self.token == 0:
            return False
        if owner not in (0, self.token):
            raise self.owned_elsewhere(owner, age_s, where)
        if owner != self.token:
            self._age = -1.0
            return False
        regranted = age_s < self._age
        self._age = age_s
        return regranted
