"""The ``sim`` robot driver: the Robot protocol directly on a SimRobotController (no Modbus).

It uses the controller exactly as a Modbus client would (target, speed, command and a new
sequence number in one write; ACK_SEQ / DONE_SEQ / status from the snapshot), so the in-process
cell behaves like the served one, and the controller's write counters count its writes too.
Timeouts are real (wall-clock) seconds, as for the Modbus drivers; the simulated motion runs
``time_scale`` times faster.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pivotd.configtools import from_mapping
from pivotd.drivers.robot.heartbeat import HeartbeatWatch
from pivotd.drivers.robot.lease import LeaseHolder
from pivotd.drivers.sim.controller import (
    Command,
    ControllerRefusal,
    ControllerSnapshot,
    SimRobotController,
)
from pivotd.errors import (
    ConfigError,
    RobotConnectionLost,
    RobotEStop,
    RobotFault,
    RobotHeartbeatLost,
    RobotLimitError,
    RobotRefused,
    RobotTimeout,
)
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits
from pivotd.protocols import ControllerLimits, RobotStatus


@dataclass(frozen=True)
class SimRobotSettings:
    """``sim`` robot keys. ``limits``: null = the simulated controller's own limits."""

    limits: RobotLimits | None = field(default=None, metadata={
        "doc": "joint limits checked before anything is written; null: the controller's"})
    move_timeout_s: float = field(default=60.0, metadata={
        "min": 0.01, "max": 3600.0, "doc": "default in-position timeout, real seconds"})
    ack_timeout_s: float = field(default=1.0, metadata={
        "min": 0.01, "max": 60.0, "doc": "wait for the acknowledgement, real seconds"})
    poll_interval_s: float = field(default=0.005, metadata={
        "min": 0.0005, "max": 10.0, "doc": "status poll period, real seconds"})
    heartbeat_timeout_s: float = field(default=0.8, metadata={
        "min": 0.05, "max": 60.0, "doc": "the controller's HEARTBEAT unchanged this long "
        "(real seconds, at least 3 heartbeat periods of the simulated clock) is a frozen "
        "controller: error 207"})
    lease_s: float = field(default=2.0, metadata={
        "min": 0.0, "max": 60.0, "doc": "the ownership lease asked for at connect and renewed "
        "with every poll (the controller clock's real s); 0: none"})


class SimRobot:
    """Robot protocol on the in-process simulated controller.

    Settings keys: limits, move_timeout_s, ack_timeout_s, poll_interval_s (see
    :class:`SimRobotSettings`). The controller comes from ``context.sim_cell.controller``.
    """

    kind = "sim"

    def __init__(self, name: str, controller: SimRobotController,
                 settings: SimRobotSettings | None = None,
                 timeout_clock: Callable[[], float] | None = None) -> None:
        """``timeout_clock``: seconds for the move and acknowledgement timeouts (default the
        event loop's real clock; the safety fuzz passes the simulated cell's time source so
        that a stalled move times out deterministically)."""
        self.timeout_clock = timeout_clock
        self.name = name
        self.controller = controller
        self.settings = settings or SimRobotSettings()
        self.limits = self.settings.limits or controller.settings.limits
        self._connected = False
        self._seq = 0
        self._lock = asyncio.Lock()
        self.controller_limits: ControllerLimits | None = None
        self._stop_pending = False
        self.connections = 0
        self._hb_out = 0  # what we write to HEARTBEAT_IN
        self._hb = HeartbeatWatch()  # the controller's HEARTBEAT through the polls (real s)
        self.lease = LeaseHolder(name, self.settings.lease_s)

    @classmethod
    def from_config(cls, name: str, settings: Mapping[str, Any], context: Any = None
                    ) -> SimRobot:
        from pivotd.drivers.robot.modbus import check_limits_mapping

        key_path = getattr(context, "key_path", "") or "robot"
        check_limits_mapping(settings, key_path)
        s = from_mapping(SimRobotSettings, dict(settings), key_path)
        cell = getattr(context, "sim_cell", None)
        controller = getattr(cell, "controller", None)
        if not isinstance(controller, SimRobotController):
            raise ConfigError(f"{key_path}.driver: 'sim' needs the simulated cell (sim.scene)")
        return cls(name, controller, s)

    async def connect(self) -> None:
        self._connected = True
        self.connections += 1  # links established (the motion guard's lost-link check)
        self._hb.reset()
        snap = self.controller.snapshot()
        self._hb_out = snap.heartbeat_in  # continue it: the same value is no heartbeat
        if self.lease.enabled:
            token = self.lease.start()
            self._hb_out = self._hb_out % 0xFFFF + 1
            self.controller.write(heartbeat_in=self._hb_out, lease_token=token,
                                  lease_s=self.lease.lease_s)
            snap = self.controller.snapshot()
            self.lease.check(snap.lease_owner, snap.lease_age_s)  # another owner: no moves
        self._seq = snap.cmd_seq  # 0 for a new lease; a renewed one goes on
        if self._stop_pending:
            await self.stop()
        cs = self.controller.settings
        self.controller_limits = ControllerLimits(
            cs.limits.lower, cs.limits.upper, cs.max_speed_mm_s, cs.max_speed_deg_s,
            cs.comm_timeout_s)

    def _heartbeat_timeout_s(self) -> float:
        clock = self.controller.clock
        return max(self.settings.heartbeat_timeout_s,
                   3.0 * clock.to_real(self.controller.settings.heartbeat_period_s))

    def _poll(self) -> ControllerSnapshot:
        """One status poll: write HEARTBEAT_IN (the controller's comm watchdog), read the
        state, check that the controller's HEARTBEAT advances (RobotHeartbeatLost)."""
        self._check_link()
        self._hb_out = self._hb_out % 0xFFFF + 1
        lease = ({"lease_token": self.lease.token, "lease_s": self.lease.lease_s}
                 if self.lease.token else {})
        try:
            self.controller.write(heartbeat_in=self._hb_out, **lease)
        except ControllerRefusal as exc:  # pragma: no cover - 1..65535 is always valid
            raise RobotRefused(f"robot {self.name!r}: heartbeat refused: {exc}") from exc
        snap = self.controller.snapshot()
        if self.lease.check(snap.lease_owner, snap.lease_age_s):
            self._seq = snap.cmd_seq  # the lease had lapsed and was taken again: from 0
        now = self.controller.clock.real_now()
        stayed = self._hb.seen(snap.heartbeat, now, self._heartbeat_timeout_s())
        if stayed is not None:
            raise RobotHeartbeatLost(
                f"robot {self.name!r}: the controller's HEARTBEAT has stayed "
                f"{snap.heartbeat} for {stayed:.2f} s: controller frozen")
        return snap

    async def close(self) -> None:
        if self._connected and self.lease.token:
            self.controller.write(lease_token=self.lease.token, lease_s=0.0)  # release
        self.lease.token = 0
        self._connected = False

    def _check_link(self) -> None:
        if not self._connected:
            raise RobotConnectionLost(f"robot {self.name!r}: not connected (call connect())")

    async def read_joints(self) -> Joints:
        self._check_link()
        joints = self.controller.reported_joints
        self.lease.mark_read()
        return joints

    async def status(self) -> RobotStatus:
        if not self._connected:
            return RobotStatus(False, False, False, False, False, 0, False)
        try:
            s = self._poll()
        except RobotHeartbeatLost:
            return RobotStatus(False, False, False, False, False, 0, False)
        return RobotStatus(connected=True, ready=s.ready, moving=s.moving,
                           in_position=s.in_position, fault=s.fault, fault_code=s.fault_code,
                           estop=s.estop)

    def _raise_state(self, snap: ControllerSnapshot, what: str) -> None:
        if snap.estop:
            raise RobotEStop(f"robot {self.name!r}: {what}: e-stop active")
        if snap.fault:
            err = RobotFault(f"robot {self.name!r}: {what}: controller fault {snap.fault_code}")
            err.fault_code = snap.fault_code  # type: ignore[attr-defined]
            raise err

    def _command(self, command: Command, **values: Any) -> int:
        if self.lease.token and command != Command.STOP:
            self._poll()  # renews the lease (taken again if it lapsed: the seq restarts)
            if command == Command.MOVE:
                self.lease.require_since_read()
            else:
                self.lease.require()
        self._seq = self._seq % 0xFFFF + 1
        if self.lease.token:
            values["lease_token"] = self.lease.token
        try:
            self.controller.write(command=int(command), seq=self._seq, **values)
        except ControllerRefusal as exc:
            snap = self.controller.snapshot()
            self.lease.check(snap.lease_owner, snap.lease_age_s)  # owned elsewhere: 211
            raise RobotRefused(f"robot {self.name!r}: controller refused the write: {exc}") \
                from exc
        snap = self.controller.snapshot()
        if snap.ack_seq == self._seq and snap.rejected:
            self._raise_state(snap, f"command {int(command)} rejected")
            raise RobotRefused(f"robot {self.name!r}: command rejected ({snap.reject_reason})")
        return self._seq

    async def move_to(self, target: Joints, speed: float = 1.0,
                      timeout_s: float | None = None) -> Joints:
        """Move and wait until in position (see pivotd.protocols.Robot.move_to)."""
        self._check_link()
        self.limits.check(target)
        if not (math.isfinite(speed) and 0.0 < speed <= 1.0):
            raise RobotLimitError(f"speed {speed} is not in (0, 1]")
        limit = self.settings.move_timeout_s if timeout_s is None else float(timeout_s)
        now = self.timeout_clock or asyncio.get_running_loop().time
        deadline = now() + limit
        await self.wait_alive()
        async with self._lock:
            seq = self._command(Command.MOVE, target=target, speed=float(speed))
        while True:
            try:
                snap = self._poll()
            except RobotHeartbeatLost:
                await self._stop_quietly()
                raise
            self._raise_state(snap, f"move seq {seq}")
            if snap.done_seq == seq and snap.in_position:
                return snap.reported
            if snap.ack_seq != seq:
                raise RobotRefused(f"robot {self.name!r}: move seq {seq} superseded by "
                                   f"seq {snap.ack_seq}")
            if now() >= deadline:
                await self.stop()
                raise RobotTimeout(f"robot {self.name!r}: move seq {seq} not in position "
                                   f"within {limit:g} s")
            await asyncio.sleep(self.settings.poll_interval_s)

    async def wait_alive(self) -> None:
        """Return once the controller's HEARTBEAT is proven alive (drivers/robot/heartbeat.py);
        RobotHeartbeatLost if it stays put for the heartbeat timeout: no MOVE goes to a
        controller not seen alive (as the Modbus driver)."""
        clock = self.controller.clock
        while not self._hb.alive(clock.real_now(), self._heartbeat_timeout_s()):
            self._poll()  # raises RobotHeartbeatLost once unchanged for the timeout
            if self._hb.alive(clock.real_now(), self._heartbeat_timeout_s()):
                return
            await asyncio.sleep(self.settings.poll_interval_s)

    async def _stop_quietly(self) -> None:
        try:
            await self.stop()
        except Exception:  # noqa: BLE001 - the error being raised is the one to report
            pass

    async def stop(self) -> None:
        """STOP now; over a lost link the stop is remembered and sent first thing once the
        link is back (a transient drop must not let the robot finish its move)."""
        if not self._connected:
            self._stop_pending = True
        self._check_link()
        async with self._lock:
            self._command(Command.STOP)
        self._stop_pending = False

    async def reset_fault(self) -> None:
        """Clear a latched fault (and the simulated e-stop)."""
        self._check_link()
        async with self._lock:
            self._command(Command.RESET_FAULT)
