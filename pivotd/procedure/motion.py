"""The motion guard: the one place in pivotd that moves a robot (docs/safety.md).

Every command that can move the robot - the four jobs, ``pivotd robot move``, the approach,
any retreat - goes through :class:`MotionGuard`; nothing else calls a driver's ``move_to``
(tests/procedure/test_motion_guard.py greps the code base for it). The drivers' own limit
checks stay as a second layer, the controller's own limits and safety as the third.

Before a move, in this order:

1. the controller's status: connected, READY, not MOVING, no fault, no e-stop
   (RobotNotReady 208, RobotFault 203, RobotEStop 204) - nothing is sent otherwise;
2. the joints the robot reports now, finite (NonFiniteValue 507): the path starts there;
3. :meth:`pivotd.procedure.safety.SafetyGuard.check_target`: the target, the joint limits
   (the config's intersected with what the controller reported at connect), tilt, step,
   length per move kind, deviation, and the whole joint-space path against the keep-in and
   keep-out zones;
4. the speed: ``calibration.speed`` capped by ``safety.max_speed_mm_s`` / ``max_speed_deg_s``
   (per axis, physical units, converted with the controller's reported axis speeds, or the
   hard envelope's when it reports none: slower, never faster), by the ``near_speed`` caps
   when the tip comes within ``near_reference_mm`` of the reference point, and by
   ``descent_speed_mm_s`` for the approach's final descent.

After the move the reported joints must be finite too (the robot is stopped otherwise).

The checks of step 3 (the joint-space path sampled every fraction of a millimetre, its
forward kinematics, the zones: several milliseconds of numpy per move) and the planning of
split moves run on the vision worker (pivotd/procedure/worker.py), not on the event loop,
which serves the PLC meanwhile. The guard's state is only touched by the job awaiting them,
so no two threads use it at once.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence

import numpy as np

from pivotd.errors import (
    JointLimitExceeded,
    KeepInViolation,
    KeepOutViolation,
    RobotConnectionLost,
    RobotEStop,
    RobotFault,
    RobotLimitError,
    RobotNotReady,
    SafetyError,
)
from pivotd.joints import Joints
from pivotd.kinematics import RobotLimits, pivot_position, reorient_about_point
from pivotd.procedure.config import ENVELOPE_SPEED_DEG_S, ENVELOPE_SPEED_MM_S
from pivotd.procedure.safety import (
    MoveCheck,
    MoveKind,
    SafetyGuard,
    finite_joints,
    finite_vector,
)
from pivotd.procedure.tool_table import ApproachStop, approach_stops
from pivotd.procedure.worker import run_in_vision_worker
from pivotd.protocols import ControllerLimits, Robot

log = logging.getLogger("pivotd.procedure")

#: a reorientation whose direct path leaves a zone is split in half at most this many times
#: (2**5 = 32 segments): each half swings the tip far less (the deviation shrinks ~4x)
MAX_SPLIT_DEPTH = 5
#: a target this close to where the robot is (per axis, mm / deg: below its positioning
#: noise) is not sent: the robot is already there
ALREADY_THERE_MM = 0.002
ALREADY_THERE_DEG = 0.002
#: an axis whose commanded target changed by more than this (x, y, z mm; azimuth, tilt deg)
#: moved: its direction is the side it came to rest from (MotionGuard.rest_side). The rotary
#: step is above the ~0.001 deg by which a servo move re-commands the rotary axes where the
#: encoders say they are (not a move of their gears)
APPROACH_STEP = np.array([1e-5, 1e-5, 1e-5, 0.005, 0.005])

#: what the approach calls at each of its stops (the job's tool check): rules tools out on the
#: guard or raises (ToolMismatch) - the robot then moves no further
LookAtStop = Callable[[ApproachStop, Joints], Awaitable[None]]
#: smallest speed fraction ever sent (the controller accepts (0, 1])
MIN_SPEED_FRACTION = 1e-4
#: Planned moves stay this far inside a joint limit (mm): the controller rounds targets.
LIMIT_MARGIN_MM = 0.01


def controller_joint_limits(robot: Robot) -> RobotLimits | None:
    """The joint limits the driver read from the controller at connect, if any."""
    limits: ControllerLimits | None = getattr(robot, "controller_limits", None)
    if limits is None:
        return None
    try:
        return RobotLimits(limits.lower, limits.upper)
    except ValueError as exc:
        raise RobotNotReady(f"the controller reports unusable joint limits: {exc}") from exc


class MotionGuard:
    """The robot behind the guard: ``move`` checks, then sends, and counts the moves sent.

    ``current`` is the last joints the robot reported (after read_joints or a move); None
    after a failed move (the robot may be anywhere: read again before the next one).
    """

    def __init__(self, robot: Robot, guard: SafetyGuard, speed: float = 1.0,
                 move_timeout_s: float = 30.0) -> None:
        self.robot = robot
        self.guard = guard
        self.speed = speed
        self.move_timeout_s = move_timeout_s
        self.moves_sent = 0
        self.moves_by_kind: dict[str, int] = {}
        self.moving_s = 0.0  # wall time in move() this job: its checks and the motion (s)
        self.current: Joints | None = None
        # per axis x, y, z, azimuth, tilt the sign of its last commanded move (+1, -1; 0: not
        # moved in this job): the side a backlash-affected axis came to rest from
        self.rest_side = np.zeros(5)
        self._last_target: np.ndarray | None = None
        self.last_check: MoveCheck | None = None
        self.last_speed: float | None = None
        self._limits_narrowed = False
        # the driver's count of established links when the job was made (at the PLC's Start,
        # before anything else it waits for), re-taken when it runs again (Unhold): a job
        # never moves across a lost link, even one that came back meanwhile
        self.link_count: int | None = self._links()
        self._runs = 0

    # --- state ------------------------------------------------------------------------------
    def _narrow_limits(self) -> None:
        if not self._limits_narrowed:
            self.guard.narrow_limits(controller_joint_limits(self.robot))
            self._limits_narrowed = True

    def begin_job(self) -> None:
        """A job (re)starts: forget the counts and the position; a re-run (Unhold) takes the
        link it runs on now, the first run keeps the one seen when the job was made."""
        self.moves_sent = 0
        self.moves_by_kind = {}
        self.moving_s = 0.0
        self.current = None
        self.rest_side = np.zeros(5)
        self._last_target = None
        if self._runs or self.link_count is None:
            self.link_count = self._links()
        self._runs += 1

    def _links(self) -> int | None:
        links = getattr(self.robot, "connections", None)
        return links if isinstance(links, int) else None

    async def check_ready(self, what: str = "move") -> None:
        """RobotNotReady / RobotFault / RobotEStop unless the controller is connected, READY,
        not MOVING, without fault and e-stop; RobotConnectionLost when the link was lost since
        the job began, down now or lost and re-established (the controller's watchdog may have
        halted a move, the PLC may have been told the job stopped: a job does not carry on
        across it)."""
        status = await self.robot.status()
        links = self._links()
        if self.link_count is None:
            self.link_count = links
        elif links is not None and links != self.link_count:
            raise RobotConnectionLost(
                f"{what}: the link to the robot controller was lost and re-established during "
                "the job; nothing sent (start the job again)")
        if status.estop:
            raise RobotEStop(f"{what}: the robot's e-stop is active; nothing sent")
        if status.fault:
            raise RobotFault(f"{what}: the robot reports fault {status.fault_code}; nothing "
                             "sent (pivotd robot reset-fault, or the PLC's Clear)")
        if not status.connected:
            if self.link_count:
                # connected when the job began: the link was lost during it (the heartbeat
                # may notice before the job's next request does): the same error either way
                raise RobotConnectionLost(
                    f"{what}: the link to the robot controller was lost during the job; "
                    "nothing sent")
            raise RobotNotReady(f"{what}: the robot controller is not connected; nothing sent")
        if not status.ready:
            raise RobotNotReady(f"{what}: the robot controller is not READY; nothing sent")
        if status.moving:
            raise RobotNotReady(f"{what}: the robot is still moving; nothing sent")

    async def read_joints(self) -> Joints:
        """The robot's actual joints (also stored as ``current``); NonFiniteValue if the
        controller reports a NaN or an infinity."""
        self.current = None
        joints = finite_joints(await self.robot.read_joints(), "the robot's reported joints")
        self.current = joints
        return joints

    # --- speed --------------------------------------------------------------------------------
    def speed_fraction(self, check: MoveCheck, cap_mm_s: float | None = None,
                       delta: np.ndarray | None = None) -> float:
        """The speed fraction for a checked move (see the module docstring, step 4).

        The controller runs every axis at one fraction of its own maximum, synchronised to
        the slowest (a straight joint-space line): with the joint deltas ``delta`` the fraction
        is the fastest at which no axis exceeds its cap (per axis: linear mm/s, rotary deg/s);
        without them, the tighter of the two caps' ratios.
        """
        lim = self.guard.limits
        vmax = self._axis_speeds()
        mm_s, deg_s = lim.max_speed_mm_s, lim.max_speed_deg_s
        if check.near_mm <= lim.near_reference_mm:
            mm_s, deg_s = min(mm_s, lim.near_speed_mm_s), min(deg_s, lim.near_speed_deg_s)
        if cap_mm_s is not None:
            mm_s = min(mm_s, cap_mm_s)
        caps = np.array([mm_s] * 3 + [deg_s] * 2)
        fraction = float(np.min(caps / vmax))
        if delta is not None:
            d = np.abs(np.asarray(delta, dtype=float))
            need = float(np.max(d / caps))  # shortest duration the caps allow (s)
            full = float(np.max(d / vmax))  # duration at fraction 1 (s)
            if need > 0.0:
                fraction = full / need
        fraction = min(self.speed, fraction, 1.0)
        return max(fraction, MIN_SPEED_FRACTION)

    def _axis_speeds(self) -> np.ndarray:
        """Per axis the controller's speed at fraction 1 (mm/s x3, deg/s x2): as reported at
        connect, else the hard envelope's (so the caps hold on any controller)."""
        reported: ControllerLimits | None = getattr(self.robot, "controller_limits", None)
        vmax_mm, vmax_deg = ENVELOPE_SPEED_MM_S, ENVELOPE_SPEED_DEG_S
        if reported is not None and reported.max_speed_mm_s > 0 and \
                reported.max_speed_deg_s > 0 and math.isfinite(reported.max_speed_mm_s) and \
                math.isfinite(reported.max_speed_deg_s):
            vmax_mm, vmax_deg = reported.max_speed_mm_s, reported.max_speed_deg_s
        return np.array([vmax_mm] * 3 + [vmax_deg] * 2)

    def move_timeout(self, delta: np.ndarray, fraction: float) -> float:
        """The in-position timeout of a move (s): the configured one, or twice the move's
        cruise duration at ``fraction`` plus 2 s when that is longer (a slow long move)."""
        expected = float(np.max(np.abs(delta) / (self._axis_speeds() * fraction)))
        return max(self.move_timeout_s, 2.0 * expected + 2.0)

    # --- moves --------------------------------------------------------------------------------
    async def move(self, target: Joints, kind: MoveKind, cap_mm_s: float | None = None
                   ) -> Joints:
        """Check ``target`` (raises, nothing sent), then move; return the reported joints."""
        started = time.perf_counter()
        try:
            return await self._move(target, kind, cap_mm_s)
        finally:
            self.moving_s += time.perf_counter() - started

    async def _move(self, target: Joints, kind: MoveKind, cap_mm_s: float | None) -> Joints:
        self._narrow_limits()
        await self.check_ready(f"{kind} move")
        current = await self.read_joints()
        # off the event loop (module docstring); it raises the violated limit's error here
        check = await run_in_vision_worker(self.guard.check_target, target, current, kind)
        delta = target.as_array() - current.as_array()
        if np.all(np.abs(delta[:3]) <= ALREADY_THERE_MM) and \
                np.all(np.abs(delta[3:]) <= ALREADY_THERE_DEG):
            return current  # already there (a pre-pose straight above): nothing to send
        speed = self.speed_fraction(check, cap_mm_s, delta)
        log.debug("%s move to %s (step %.4f mm, %.3f deg, deviation %.4f mm, %d path samples,"
                  " speed %.4f)", kind, target, check.step_mm, check.rotation_deg,
                  check.deviation_mm, check.samples, speed)
        # one turn of the event loop before sending: a Stop / Abort / Hold the PLC sent
        # meanwhile cancels this job here, before the MOVE is written, not after it
        await asyncio.sleep(0)
        self.moves_sent += 1
        self.moves_by_kind[kind] = self.moves_by_kind.get(kind, 0) + 1
        # against the previous commanded target (what the axis' gears last followed)
        step = target.as_array() - (self._last_target if self._last_target is not None
                                    else current.as_array())
        moved = np.abs(step) > APPROACH_STEP
        self.rest_side = np.where(moved, np.sign(step), self.rest_side)
        self._last_target = target.as_array()
        self.last_check, self.last_speed = check, speed
        # the robot may be anywhere after a failed move: forget the position until re-read
        self.current = None
        reached = await self.robot.move_to(target, speed=speed,
                                           timeout_s=self.move_timeout(delta, speed))
        try:
            finite_joints(reached, f"{kind} move: the joints reported after the move")
        except SafetyError:
            await self.stop_quietly()
            raise
        self.current = reached
        return reached

    def about_pivot(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                    tilt: float, near: Joints | None = None) -> Joints:
        """Joints putting the TCP estimate ``tcp_mm`` at ``point_mm`` (base, mm) with the
        given orientation; the azimuth is taken +-360 deg where that is a shorter turn from
        ``near`` and within the joint limits."""
        tcp = finite_vector(tcp_mm, "TCP estimate")
        point = finite_vector(point_mm, "pivot point")
        if not (math.isfinite(azimuth) and math.isfinite(tilt)):
            raise JointLimitExceeded(f"orientation ({azimuth}, {tilt}) deg is not finite")
        candidates = [azimuth]
        if near is not None:
            candidates = sorted((azimuth + k for k in (-360.0, 0.0, 360.0)),
                                key=lambda a: abs(a - near.azimuth))
        last: Joints | None = None
        for a in candidates:
            try:
                joints = reorient_about_point(tcp, point, a, tilt, self.guard.geometry)
            except RobotLimitError as exc:  # pragma: no cover - no limits given
                raise JointLimitExceeded(str(exc)) from exc
            last = joints
            if self.guard.joint_limits.contains(joints):
                return joints
        assert last is not None
        return last

    def plan_about_pivot(self, start: Joints, tcp_mm: np.ndarray, point_mm: np.ndarray,
                         azimuth: float, tilt: float, kind: MoveKind,
                         unwrap: bool = True) -> list[Joints]:
        """Waypoints from ``start`` to the orientation about ``point_mm``: the direct move if
        its path passes the guard, else halves (orientation and pivot interpolated, each
        reoriented about the pivot) up to MAX_SPLIT_DEPTH times. Every segment is checked here;
        :meth:`move` checks each again before sending it."""
        tcp = finite_vector(tcp_mm, "TCP estimate")
        start_point = pivot_position(start, tcp, self.guard.geometry)
        end = self.about_pivot(tcp, point_mm, azimuth, tilt, start if unwrap else None)

        def plan(a: Joints, b: Joints, pa: np.ndarray, pb: np.ndarray, depth: int
                 ) -> list[Joints]:
            try:
                self.guard.check_target(b, a, kind)
                return [b]
            except (KeepInViolation, KeepOutViolation):
                if depth >= MAX_SPLIT_DEPTH:
                    raise
            pm = 0.5 * (pa + pb)
            mid = reorient_about_point(tcp, pm, 0.5 * (a.azimuth + b.azimuth),
                                       0.5 * (a.tilt + b.tilt), self.guard.geometry)
            return plan(a, mid, pa, pm, depth + 1) + plan(mid, b, pm, pb, depth + 1)

        return plan(start, end, start_point, finite_vector(point_mm, "pivot point"), 0)

    async def move_about_pivot(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                               tilt: float, kind: MoveKind, unwrap: bool = True) -> Joints:
        """Put the TCP estimate at ``point_mm`` with the orientation, through as many guarded
        segments as the zones need (plan_about_pivot)."""
        self._narrow_limits()
        start = self.current if self.current is not None else await self.read_joints()
        # every candidate segment's path is checked: off the event loop (module docstring)
        waypoints = await run_in_vision_worker(self.plan_about_pivot, start, tcp_mm, point_mm,
                                               azimuth, tilt, kind, unwrap)
        if len(waypoints) > 1:
            log.info("%s move split into %d segments to keep the path inside the zones", kind,
                     len(waypoints))
        reached = start
        for w in waypoints:
            reached = await self.move(w, kind)
        return reached

    async def approach(self, tcp_mm: np.ndarray, point_mm: np.ndarray, azimuth: float,
                       tilt: float, look: LookAtStop | None = None) -> Joints:
        """A job's first move: lift straight up if the tip is below the pre-pose, go to the
        pre-pose ``approach_clearance_mm`` above the standoff, then descend at
        ``descent_speed_mm_s`` through the stops of
        :func:`pivotd.procedure.tool_table.approach_stops` (``look(stop, joints)`` at each:
        it rules tools out or raises; the last stop is the first pose). The standoff is the
        first stop: where no tool of the table still a candidate has its tip lower than the
        first pose's point. Without ``look`` the descent goes straight to the first pose.
        Returns the reported joints at the first pose."""
        self._narrow_limits()
        lim = self.guard.limits
        g = self.guard.geometry
        start = await self.read_joints()
        point = finite_vector(point_mm, "pivot point")
        # the job's own azimuth, not the nearest equivalent: its later poses follow the plan
        # from there (an approach may turn farther; max_move.approach allows it)
        target = self.about_pivot(tcp_mm, point, azimuth, tilt)
        stops = [ApproachStop(0.0, (self.guard.tool_id,))]
        if look is not None and not self.guard.confirmed:
            stops = approach_stops(target, self.guard.tools, self.guard.tool_id,
                                   self.guard.candidates, lim.tool_check.max_tip_error_mm, g)
        # the pre-pose above the standoff, within the z joint limit (a stop the limit leaves
        # no room for is refused by the guard when the descent gets there)
        clearance = self._approach_clearance(tcp_mm, point, azimuth, tilt, target,
                                             stops[0].lift_mm + lim.approach_clearance_mm)
        up = np.array([0.0, 0.0, clearance])
        if clearance > 0.0:
            nominal = self.guard.nominal_tcp_mm
            tip_now = pivot_position(start, nominal, g)
            tip_pre = pivot_position(target, nominal, g) + up
            # never above the z joint limit: the flange of a long tool is near it already
            rise = min(tip_pre[2] - tip_now[2],
                       self.guard.joint_limits.upper.z - start.z - LIMIT_MARGIN_MM)
            if rise > 1e-6:
                await self.move(_linear(start, np.array([0.0, 0.0, rise]), g), "retreat")
            await self.move_about_pivot(tcp_mm, point + up, azimuth, tilt, "approach",
                                        unwrap=False)
        reached = start
        for stop in stops:
            if not set(stop.expected) & set(self.guard.candidates):
                continue  # every tool this stop is for was ruled out at an earlier one
            joints = self.about_pivot(tcp_mm, point + np.array([0.0, 0.0, stop.lift_mm]),
                                      azimuth, tilt)
            reached = await self.move(joints, "approach", cap_mm_s=lim.descent_speed_mm_s)
            if look is not None:
                await look(stop, reached)
        return reached

    def _approach_clearance(self, tcp_mm: np.ndarray, point: np.ndarray, azimuth: float,
                            tilt: float, target: Joints, wanted: float) -> float:
        """The pre-pose height above the first pose (mm, base +z): ``wanted`` (the standoff's
        lift plus ``approach_clearance_mm``), or less when the z joint limit leaves less room
        above the first pose (a long tool, e.g. a 200 mm stylus, puts the flange near the top
        of the z axis); 0: no pre-pose, the approach goes straight to the first pose at the
        descent speed (its path is checked against the zones like every move's)."""
        if wanted <= 0.0:
            return 0.0
        pre = self.about_pivot(tcp_mm, point + np.array([0.0, 0.0, wanted]), azimuth, tilt)
        top = self.guard.joint_limits.upper.z - LIMIT_MARGIN_MM
        if pre.z <= top:
            return wanted
        per_mm = (pre.z - target.z) / wanted  # joint z per mm of base z
        clearance = max(0.0, (top - target.z) / per_mm) if per_mm > 0 else 0.0
        clearance = clearance if clearance > 0.1 else 0.0
        log.info("approach: pre-pose %.1f mm above the first pose instead of %.1f mm (the z "
                 "joint limit %.1f mm is %.1f mm above it)", clearance, wanted,
                 self.guard.joint_limits.upper.z, self.guard.joint_limits.upper.z - target.z)
        return clearance

    async def stop_quietly(self) -> None:
        """Stop the robot; never raises (a lost link cannot be stopped through it, and the
        error that ended the job is the one to report). Shielded from cancellation."""
        try:
            await asyncio.shield(self.robot.stop())
        except BaseException as exc:  # noqa: BLE001 - best effort by design
            log.warning("stopping the robot failed: %s", exc)


def _linear(joints: Joints, delta_base_mm: np.ndarray, geometry) -> Joints:  # noqa: ANN001
    dq = np.linalg.solve(geometry.linear_matrix(), delta_base_mm)
    return joints.replace(x=joints.x + dq[0], y=joints.y + dq[1], z=joints.z + dq[2])


def linear_move(joints: Joints, delta_base_mm: Sequence[float] | np.ndarray,
                geometry) -> Joints:  # noqa: ANN001
    """Joints that displace the flange by ``delta_base_mm`` (base frame) with the linear axes
    only (NonFiniteValue for a NaN/inf displacement)."""
    return _linear(joints, finite_vector(delta_base_mm, "linear displacement"), geometry)
