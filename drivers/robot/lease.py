"""The master's side of the controller's ownership lease (docs/robot-register-map.md,
"Ownership"), shared by the Modbus drivers and the in-process simulated one.

A driver asks for the lease at connect with a random session token, renews it with every
HEARTBEAT_IN write (and right before every MOVE and RESET_FAULT), writes the token with every
command, releases it at close, and checks LEASE_OWNER on every status poll. Another master
holding it does not stop reading (``pivotd robot status``, a daemon restarted while its dead
predecessor's lease runs out); a MOVE or RESET_FAULT then is RobotOwnedElsewhere (211), and
so is losing a held lease to another token. An expired lease taken again (its LEASE_AGE_S
restarted) means the controller restarted the sequence numbers, so the driver does too.
"""

from __future__ import annotations

import secrets

from pivotd.errors import RobotOwnedElsewhere, RobotRefused


def new_token() -> int:
    """A random non-zero 32-bit session token."""
    return secrets.randbits(32) or 1


class LeaseHolder:
    """What a driver knows about its lease: ``token`` (0: none asked for yet), ``lease_s``,
    ``held`` (the controller said we own it) and the other master seen last (``foreign``)."""

    def __init__(self, robot: str, lease_s: float) -> None:
        self.robot = robot
        self.lease_s = float(lease_s)
        self.token = 0
        self.held = False
        self.foreign: tuple[int, float] | None = None
        self._age = -1.0
        self.epoch = 0  # bumped at every grant seen: the lease is one unbroken holding
        self._read_epoch: int | None = None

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
        """After a poll (LEASE_OWNER, LEASE_AGE_S). True when our lease was granted anew
        since the last check (the controller restarted the sequence numbers at 0). Another
        master holding it is remembered (reads go on; :meth:`require` refuses commands), and
        is RobotOwnedElsewhere at once when it took the lease from us."""
        if not self.enabled or self.token == 0:
            return False
        if owner == self.token:
            regranted = age_s < self._age
            if regranted or not self.held:
                self.epoch += 1
            self.held, self.foreign = True, None
            self._age = age_s
            return regranted
        lost = self.held
        self.held, self._age = False, -1.0
        self.foreign = (owner, age_s) if owner else None
        if lost and owner:
            raise self.owned_elsewhere(owner, age_s, where)
        return False

    def mark_read(self) -> None:
        """The joints were read now: a move from them is sent only within this holding
        (-1: read while another master, or nobody, held the lease)."""
        self._read_epoch = self.epoch if self.held else -1

    def require_since_read(self, where: str = "") -> None:
        """Before a MOVE (after renewing): the lease held, without a break, since the joints
        were last read (if they were read at all) - else another master may have moved the
        robot after its start was read and checked (RobotRefused; RobotOwnedElsewhere when
        another master holds it)."""
        if not self.enabled or not self.token:
            return
        self.require(where)
        if self._read_epoch is not None and self._read_epoch != self.epoch:
            place = f" at {where}" if where else ""
            raise RobotRefused(
                f"robot {self.robot!r}{place}: the ownership lease was taken after the joints "
                "were read: the move was checked from a start another master may have "
                "changed; nothing sent (read the position again)")

    def require(self, where: str = "") -> None:
        """Before a MOVE or RESET_FAULT (after renewing): RobotOwnedElsewhere unless held."""
        if self.enabled and self.token and not self.held:
            owner, age = self.foreign or (0, 0.0)
            if owner:
                raise self.owned_elsewhere(owner, age, where)
