"""The simulated 5-axis robot controller: a state machine independent of any field bus.

Axes x, y, z (mm) and azimuth, tilt (deg), as :class:`pivotd.joints.Joints`. The controller is
driven lazily by a :class:`~pivotd.drivers.sim.clock.SimClock`: every access first advances the
state to ``clock.now()``, so no background task is needed and the state is a pure function of the
commands received and the simulated time.

Commands follow the sequence-number handshake of docs/robot-register-map.md: the client writes
a target, a speed, a command code and a new sequence number; the controller acknowledges the
sequence number at once (``ack_seq``) and reports it as done (``done_seq``) when the command has
finished (for a move: the axes have arrived *and* settled). Writing the same sequence number
again is a no-op, so a re-sent write can never start a second move.

Truth and measurement. A move to target T goes TRULY to ``quantise(T, command_resolution) +
N(0, repeatability)`` per axis (``true_joints``, what the cameras of the simulated cell see).
The controller reports the encoder reading ``quantise(true, encoder_resolution)``
(``reported_joints``), which equals the true position up to the encoder resolution.

Motion model. Per axis a trapezoidal velocity profile (max speed x speed fraction, acceleration);
the axes are synchronised to the slowest one, so the joints move on a straight line in joint
space along that axis' normalised profile. With ``time_per_move_s`` > 0 every move instead takes
``time_per_move_s / speed`` with a smooth (cubic) profile. In-position is set ``settle_s`` after
the axes arrive.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.lease import Lease
from pivotd.errors import ConfigError
from pivotd.joints import AXIS_NAMES, Joints
from pivotd.kinematics import RobotGeometry, RobotLimits

LINEAR_AXES = 3  # x, y, z are mm; azimuth, tilt are deg


class Command(enum.IntEnum):
    """Command codes of the COMMAND register."""

    NONE = 0
    MOVE = 1
    STOP = 2
    RESET_FAULT = 3


class RejectReason(enum.IntEnum):
    """Why the last acknowledged command was rejected (REJECT_REASON register)."""

    NONE = 0
    FAULT = 1
    ESTOP = 2


# Exception codes of the Modbus application protocol, used by ControllerRefusal so that the
# controller stays independent of pymodbus while the server maps refusals 1:1.
ILLEGAL_ADDRESS = 2
ILLEGAL_VALUE = 3

STATUS_READY = 1 << 0
STATUS_MOVING = 1 << 1
STATUS_IN_POSITION = 1 << 2
STATUS_FAULT = 1 << 3
STATUS_ESTOP = 1 << 4
STATUS_REJECTED = 1 << 5

FAULT_CODE_ESTOP = 1  # fault code reported while the e-stop is active
#: fault code of the comm watchdog: HEARTBEAT_IN unchanged for comm_timeout_s during a move
#: (docs/robot-register-map.md); the move halted where it was
FAULT_CODE_COMM_LOST = 20


class ControllerRefusal(Exception):
    """A write the controller refuses; nothing was changed. ``code`` is the Modbus exception."""

    def __init__(self, message: str, code: int = ILLEGAL_VALUE) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class RobotFaults:
    """Faults on demand (scene section ``robot.faults``). Every fault is off by default (0).

    Request counts are Modbus requests received by the simulated server (reads and writes, all
    connections). Move counts are moves the controller accepted, starting at 1.
    """

    drop_connection_after_requests: int = field(default=0, metadata={
        "min": 0, "doc": "serve N requests, then TCP: close the client's connection instead "
        "of answering request N+1 (once); RTU: no answers for drop_silence_s. 0 = off"})
    drop_silence_s: float = field(default=1.0, metadata={
        "min": 0.0, "max": 3600.0, "doc": "RTU only: how long the line stays silent after a "
        "drop, real seconds"})
    exception_code: int = field(default=0, metadata={
        "min": 0, "max": 11, "doc": "answer Modbus exception E (1-11) instead of serving; 0 = off"})
    exception_function: int = field(default=0, metadata={
        "min": 0, "max": 127, "doc": "only requests with this function code (3, 6, 16, ...) get "
        "the exception; 0 = any function"})
    exception_after_requests: int = field(default=0, metadata={
        "min": 0, "doc": "the first matching request after this many requests gets it"})
    exception_count: int = field(default=1, metadata={
        "min": 0, "doc": "how many matching requests get the exception; 0 = all from then on"})
    slow_response_s: float = field(default=0.0, metadata={
        "min": 0.0, "max": 3600.0, "doc": "delay every answer by S real seconds; 0 = off"})
    slow_after_requests: int = field(default=0, metadata={
        "min": 0, "doc": "slow answers start after this many requests"})
    slow_count: int = field(default=0, metadata={
        "min": 0, "doc": "how many answers are slowed; 0 = all from then on"})
    stall_move: int = field(default=0, metadata={
        "min": 0, "doc": "move N stops at stall_fraction of its path, stays 'moving' and never "
        "reaches position; 0 = off"})
    stall_fraction: float = field(default=0.5, metadata={
        "min": 0.0, "max": 1.0, "doc": "where the stalled move stops (fraction of the path)"})
    fault_during_move: int = field(default=0, metadata={
        "min": 0, "doc": "move N halts at fault_at_fraction with the fault bit and fault_code; "
        "0 = off"})
    fault_code: int = field(default=17, metadata={
        "min": 2, "max": 65535, "doc": "fault code reported by fault_during_move"})
    estop_during_move: int = field(default=0, metadata={
        "min": 0, "doc": "move N halts at fault_at_fraction with the e-stop bit; 0 = off"})
    fault_at_fraction: float = field(default=0.5, metadata={
        "min": 0.0, "max": 1.0, "doc": "where on the path a fault or e-stop strikes"})
    freeze_heartbeat_move: int = field(default=0, metadata={
        "min": 0, "doc": "from move N on the HEARTBEAT register stops advancing (a frozen "
        "controller CPU; motion goes on); 0 = off"})
    nan_joints_move: int = field(default=0, metadata={
        "min": 0, "doc": "from move N on the reported (encoder) joints read NaN; 0 = off"})


@dataclass(frozen=True)
class ControllerSettings:
    """The simulated controller (scene section ``robot``). Lengths mm, angles deg, times in
    simulated seconds.
    """

    limits: RobotLimits = field(default_factory=RobotLimits, metadata={
        "doc": "joint limits; targets outside are refused (Modbus exception 03)"})
    home: Joints = field(default_factory=Joints, metadata={
        "doc": "joint position at power-on"})
    max_speed_mm_s: float = field(default=50.0, metadata={
        "min": 1e-6, "max": 1e6, "doc": "linear axes' speed at speed fraction 1, mm/s"})
    max_speed_deg_s: float = field(default=30.0, metadata={
        "min": 1e-6, "max": 1e6, "doc": "rotary axes' speed at speed fraction 1, deg/s"})
    accel_mm_s2: float = field(default=200.0, metadata={
        "min": 1e-6, "max": 1e9, "doc": "linear axes' acceleration, mm/s^2"})
    accel_deg_s2: float = field(default=120.0, metadata={
        "min": 1e-6, "max": 1e9, "doc": "rotary axes' acceleration, deg/s^2"})
    time_per_move_s: float = field(default=0.0, metadata={
        "min": 0.0, "max": 3600.0, "doc": "if > 0: every move takes this long at speed 1 "
        "(replaces the speed/acceleration model)"})
    settle_s: float = field(default=0.2, metadata={
        "min": 0.0, "max": 3600.0, "doc": "settling time after arrival before in-position"})
    repeatability_mm: float = field(default=0.001, metadata={
        "min": 0.0, "max": 10.0, "doc": "1-sigma positioning noise of x, y, z, mm"})
    repeatability_deg: float = field(default=0.001, metadata={
        "min": 0.0, "max": 10.0, "doc": "1-sigma positioning noise of azimuth, tilt, deg"})
    command_resolution_mm: float = field(default=0.001, metadata={
        "min": 0.0, "max": 1.0, "doc": "targets are rounded to this step (0.001 or 0.01); 0 = "
        "none"})
    command_resolution_deg: float = field(default=0.001, metadata={
        "min": 0.0, "max": 1.0, "doc": "angle targets are rounded to this step; 0 = none"})
    encoder_resolution_mm: float = field(default=0.0001, metadata={
        "min": 0.0, "max": 1.0, "doc": "step of the reported (encoder) x, y, z; 0 = exact"})
    encoder_resolution_deg: float = field(default=0.0001, metadata={
        "min": 0.0, "max": 1.0, "doc": "step of the reported azimuth, tilt; 0 = exact"})
    heartbeat_period_s: float = field(default=0.1, metadata={
        "min": 1e-3, "max": 60.0, "doc": "the HEARTBEAT register counts up once per period"})
    comm_timeout_s: float = field(default=0.5, metadata={
        "min": 0.0, "max": 60.0, "doc": "a move halts with fault 20 when HEARTBEAT_IN has not "
        "changed for this long (REAL seconds; armed by the first HEARTBEAT_IN write after "
        "power-on; 0 = off). Reported in the COMM_TIMEOUT_S register"})
    seed: int | None = field(default=None, metadata={
        "doc": "seed of the repeatability noise; null = the scene's seed (or random)"})
    geometry: RobotGeometry = field(default_factory=RobotGeometry, metadata={
        "doc": "true kinematic chain (small offsets the daemon does not know); not used by the "
        "controller itself, the simulated cell uses it to place the flange"})
    faults: RobotFaults = field(default_factory=RobotFaults, metadata={
        "doc": "faults on demand"})
    lease_required: bool = field(default=True, metadata={
        "doc": "MOVE and RESET_FAULT only from the owner of an unexpired ownership lease "
        "(STOP from anyone); false: a controller of map 1.1 without the lease"})

    def validate(self) -> None:
        """Cross-field checks (called by pivotd.configtools.from_mapping)."""
        problems = self.limits.violations(self.home)
        if problems:
            raise ConfigError("home: outside the limits: " + "; ".join(problems))


@dataclass(frozen=True)
class ControllerSnapshot:
    """Everything the controller reports at one instant (what the status registers hold)."""

    time_s: float
    reported: Joints
    ready: bool
    moving: bool
    in_position: bool
    fault: bool
    estop: bool
    rejected: bool
    reject_reason: int
    fault_code: int
    ack_seq: int
    done_seq: int
    heartbeat: int
    target: Joints
    speed: float
    command: int
    cmd_seq: int
    heartbeat_in: int
    lease_owner: int = 0
    lease_age_s: float = 0.0
    lease_left_s: float = 0.0

    @property
    def status_bits(self) -> int:
        """The STATUS register (bit 0 ready, 1 moving, 2 in position, 3 fault, 4 e-stop,
        5 last command rejected)."""
        bits = 0
        for flag, bit in (
            (self.ready, STATUS_READY), (self.moving, STATUS_MOVING),
            (self.in_position, STATUS_IN_POSITION), (self.fault, STATUS_FAULT),
            (self.estop, STATUS_ESTOP), (self.rejected, STATUS_REJECTED),
        ):
            if flag:
                bits |= bit
        return bits


@dataclass
class MoveRecord:
    """One accepted MOVE as the controller executed it (the oracle's input).

    ``start``: true joints when accepted; ``target``: the commanded target; ``planned_end``:
    where the axes were going (target rounded + repeatability noise); ``t_start`` / ``t_end``:
    simulated s (``t_end`` None while moving); ``end_fraction``: how far along the straight
    joint-space line the axes got (1 = arrived); ``end_reason``: arrived, stop, fault, estop,
    comm (HEARTBEAT_IN watchdog), stall, superseded (a new MOVE), reset.
    """

    number: int
    seq: int
    t_start: float
    start: tuple[float, ...]
    target: tuple[float, ...]
    planned_end: tuple[float, ...]
    speed: float
    t_end: float | None = None
    end_fraction: float | None = None
    end_reason: str = ""
    token: int = 0  # the lease token of the master that commanded it (0: none)

    def as_json(self) -> dict[str, object]:
        return {"move": self.number, "seq": self.seq, "t_start_s": round(self.t_start, 6),
                "t_end_s": None if self.t_end is None else round(self.t_end, 6),
                "start": [round(v, 6) for v in self.start],
                "target": [round(v, 6) for v in self.target],
                "planned_end": [round(v, 6) for v in self.planned_end],
                "speed": self.speed, "end_fraction": self.end_fraction,
                "end_reason": self.end_reason}


@dataclass
class _Motion:
    """One move in progress: straight line in joint space from start to end (true joints)."""

    seq: int
    number: int
    start: np.ndarray
    end: np.ndarray
    t0: float
    duration: float
    profile: Callable[[float], float]  # tau in [0, 1] -> path fraction s in [0, 1]
    stop_at_fraction: float | None = None  # stall / fault / e-stop point (path fraction)
    stop_kind: str = ""  # "", "stall", "fault", "estop"
    arrived: bool = False

    def fraction_at(self, t: float) -> float:
        if self.duration <= 0.0:
            return 1.0
        tau = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        return float(self.profile(tau))

    def position_at_fraction(self, s: float) -> np.ndarray:
        return self.start + (self.end - self.start) * s

    def time_of_fraction(self, s: float) -> float:
        """Earliest time at which the path fraction reaches s (bisection, monotone profile)."""
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if float(self.profile(mid)) < s:
                lo = mid
            else:
                hi = mid
        return self.t0 + hi * self.duration


def _trapezoid_time(distance: float, vmax: float, accel: float) -> float:
    """Duration (s) of a rest-to-rest trapezoidal move of ``distance`` (>= 0)."""
    if distance <= 0.0:
        return 0.0
    if distance >= vmax * vmax / accel:
        return distance / vmax + vmax / accel
    return 2.0 * math.sqrt(distance / accel)


def _trapezoid_profile(
    distance: float, vmax: float, accel: float, duration: float
) -> Callable[[float], float]:
    """Normalised trapezoidal profile s(tau) of the limiting axis (s, tau in [0, 1])."""
    if distance <= 0.0 or duration <= 0.0:
        return lambda tau: 1.0
    t_acc = min(vmax / accel, duration / 2.0)
    v_peak = accel * t_acc

    def profile(tau: float) -> float:
        t = tau * duration
        if t <= t_acc:
            d = 0.5 * accel * t * t
        elif t <= duration - t_acc:
            d = 0.5 * accel * t_acc * t_acc + v_peak * (t - t_acc)
        else:
            r = duration - t
            d = distance - 0.5 * accel * r * r
        return min(max(d / distance, 0.0), 1.0)

    return profile


def _smooth_profile(tau: float) -> float:
    return tau * tau * (3.0 - 2.0 * tau)


def _quantise(values: np.ndarray, step_mm: float, step_deg: float) -> np.ndarray:
    out = np.array(values, dtype=float)
    for i in range(5):
        step = step_mm if i < LINEAR_AXES else step_deg
        if step > 0.0:
            out[i] = round(out[i] / step) * step
    return out


class SimRobotController:
    """The simulated controller. Thread-safe (one lock), driven by ``clock``.

    Write side (what a client may change): :meth:`write`. Read side: :meth:`snapshot`,
    ``true_joints``, ``reported_joints``. Counters for tests: ``writes_received`` (every call of
    :meth:`write`, accepted or refused), ``writes_refused``, ``moves_accepted``,
    ``targets_written`` (the target values accepted into the TARGET registers, the newest
    ``move_log_limit`` of them, as the move log: a soak of months must not grow it).
    """

    def __init__(
        self,
        settings: ControllerSettings | None = None,
        clock: SimClock | None = None,
        seed: int | None = None,
    ) -> None:
        self.settings = settings or ControllerSettings()
        self.clock = clock or SimClock()
        rng_seed = self.settings.seed if self.settings.seed is not None else seed
        self._rng = np.random.default_rng(rng_seed)
        self._lock = threading.RLock()
        home = self.settings.home.as_array()
        self._true = home.copy()
        self._motion: _Motion | None = None
        self._target = self.settings.home
        self._speed = 1.0
        self._command = int(Command.NONE)
        self._cmd_seq = 0
        self._heartbeat_in = 0
        self._ack_seq = 0
        self._done_seq = 0
        self._in_position = True
        self._fault_code = 0
        self._estop = False
        self._rejected = False
        self._reject_reason = int(RejectReason.NONE)
        self.faults = self.settings.faults
        self._fault_move_base = 0  # moves accepted before the armed faults were set
        self.writes_received = 0
        self.heartbeats_received = 0
        self.writes_refused = 0
        self.moves_accepted = 0
        self.targets_written: list[Joints] = []
        # every accepted MOVE, as executed (the oracle reads it); bounded like a ring
        self.move_log: list[MoveRecord] = []
        self.move_log_limit = 100_000
        self._record: MoveRecord | None = None
        # comm watchdog (real seconds): armed by the first HEARTBEAT_IN write
        self._hb_in_changed_real: float | None = None
        self._frozen_heartbeat: int | None = None
        self.comm_trips = 0
        # the ownership lease (drivers/sim/lease.py) and the token of the last command write
        self.lease = Lease()
        self._cmd_token = 0
        self.foreign_writes_refused = 0  # command writes refused: not the lease owner
        self.foreign_stops = 0  # STOPs run for a master that does not own the lease
        # called with (move number, start true joints, commanded goal) as (5,) arrays when a
        # move starts (the goal: the target after command rounding, before the noise):
        # the simulated cell's unobserved robot error (drivers/sim/unobserved.py)
        self.move_observers: list[Callable[[int, np.ndarray, np.ndarray], None]] = []

    # --- faults on demand ------------------------------------------------------------------
    def set_faults(self, faults: RobotFaults) -> None:
        """Replace the armed faults at run time (move counts keep counting from now)."""
        with self._lock:
            self._advance()
            self.faults = faults
            self._fault_move_base = self.moves_accepted
            self._frozen_heartbeat = None

    def trigger_fault(self, code: int) -> None:
        """Raise a controller fault now: motion halts, fault bit set, ``code`` reported."""
        if not 2 <= code <= 65535:
            raise ValueError(f"fault code must be 2..65535, got {code}")
        with self._lock:
            self._advance()
            self._halt("fault")
            self._fault_code = int(code)

    def trigger_estop(self) -> None:
        """Press the e-stop: motion halts, e-stop bit set (released by a RESET_FAULT command)."""
        with self._lock:
            self._advance()
            self._halt("estop")
            self._estop = True

    # --- reading ----------------------------------------------------------------------------
    @property
    def true_joints(self) -> Joints:
        """Where the robot truly is now (what the cameras see)."""
        with self._lock:
            self._advance()
            return Joints.from_array(self._true)

    @property
    def reported_joints(self) -> Joints:
        """The encoder reading: the true position rounded to the encoder resolution."""
        with self._lock:
            self._advance()
            return Joints.from_array(self._reported())

    def snapshot(self) -> ControllerSnapshot:
        """The complete reported state now."""
        with self._lock:
            self._advance()
            moving = self._motion is not None and not self._motion.arrived
            fault = self._fault_code != 0
            return ControllerSnapshot(
                time_s=self.clock.now(),
                reported=Joints.from_array(self._reported()),
                ready=not fault and not self._estop,
                moving=moving,
                in_position=self._in_position,
                fault=fault,
                estop=self._estop,
                rejected=self._rejected,
                reject_reason=self._reject_reason,
                fault_code=self._fault_code if not self._estop or fault else FAULT_CODE_ESTOP,
                ack_seq=self._ack_seq,
                done_seq=self._done_seq,
                heartbeat=self._heartbeat(),
                target=self._target,
                speed=self._speed,
                command=self._command,
                cmd_seq=self._cmd_seq,
                heartbeat_in=self._heartbeat_in,
                lease_owner=self.lease.owner,
                lease_age_s=self.lease.age_s(self.clock.real_now()),
                lease_left_s=self.lease.left_s(self.clock.real_now()),
            )

    def _heartbeat(self) -> int:
        f = self.faults
        live = int(self.clock.now() / self.settings.heartbeat_period_s) & 0xFFFF
        if f.freeze_heartbeat_move and self._fault_number() >= f.freeze_heartbeat_move:
            if self._frozen_heartbeat is None:
                self._frozen_heartbeat = live
            return self._frozen_heartbeat
        return live

    def _fault_number(self) -> int:
        """Moves accepted since the armed faults were set (the faults' move numbering)."""
        return self.moves_accepted - self._fault_move_base

    # --- writing ----------------------------------------------------------------------------
    def check_write(
        self,
        *,
        target: Joints | None = None,
        speed: float | None = None,
        command: int | None = None,
        seq: int | None = None,
        heartbeat_in: int | None = None,
    ) -> None:
        """Raise ControllerRefusal (code 03) if the values cannot be accepted; changes nothing."""
        if target is not None:
            problems = self.settings.limits.violations(target)
            if problems:
                raise ControllerRefusal("target outside the limits: " + "; ".join(problems))
        if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= 1.0):
            raise ControllerRefusal(f"speed {speed} is not in (0, 1]")
        if command is not None and command not in {c.value for c in Command}:
            raise ControllerRefusal(f"unknown command code {command}")
        for name, value in (("sequence number", seq), ("heartbeat", heartbeat_in)):
            if value is not None and not 0 <= value <= 0xFFFF:
                raise ControllerRefusal(f"{name} {value} is not in 0..65535")

    def write(
        self,
        *,
        target: Joints | None = None,
        speed: float | None = None,
        command: int | None = None,
        seq: int | None = None,
        heartbeat_in: int | None = None,
        lease_token: int | None = None,
        lease_s: float | None = None,
    ) -> None:
        """One write request: store the given registers, then run the command if ``seq`` changed.

        All values are checked first (:meth:`check_write`); a refused write changes nothing but
        the counters. A new ``seq`` runs the command code held (``command`` if given, else the
        stored one): MOVE to the stored target at the stored speed, STOP, RESET_FAULT, NONE.

        Ownership (drivers/sim/lease.py): ``lease_token`` is the writer's session token (kept
        for the commands that follow), ``lease_s`` a lease request. With ``lease_required``,
        a write of the target, speed, command or a new ``seq`` (other than a STOP) from a
        token that does not own the lease is refused (ControllerRefusal 03, nothing stored);
        a STOP from anyone halts the axes, but only the owner's STOP moves ACK/DONE (the
        sequence numbers belong to the lease).
        """
        with self._lock:
            self._advance()
            token = self._cmd_token if lease_token is None else int(lease_token)
            if lease_s is not None:
                self._request_lease(token, float(lease_s))
            if target is None and speed is None and command is None and seq is None:
                # the client's keep-alive (every poll: HEARTBEAT_IN, the lease's renewal)
                # and lease requests: counted apart from the real writes
                self.heartbeats_received += 1
            else:
                self.writes_received += 1
            try:
                self.check_write(
                    target=target, speed=speed, command=command, seq=seq,
                    heartbeat_in=heartbeat_in,
                )
                if lease_token is not None and not 0 <= lease_token <= 0xFFFFFFFF:
                    raise ControllerRefusal(f"lease token {lease_token} is not a u32")
                runs = command if command is not None else self._command
                stop = seq is not None and seq != self._cmd_seq and runs == Command.STOP
                commanding = (target is not None or speed is not None or command is not None
                              or (seq is not None and seq != self._cmd_seq))
                if stop and self.lease.owner and not self.lease.owned_by(token):
                    # STOP from anyone: the axes halt; the lease's ACK/DONE stay its own
                    self._halt("stop")
                    self.foreign_stops += 1
                    return
                if commanding and not stop and self.settings.lease_required \
                        and not self.lease.owned_by(token):
                    self.foreign_writes_refused += 1
                    owner = (f"owned by token {self.lease.owner:#010x}" if self.lease.owner
                             else "not leased")
                    raise ControllerRefusal(f"command from token {token:#010x}: the controller "
                                            f"is {owner}")
            except ControllerRefusal:
                self.writes_refused += 1
                raise
            if lease_token is not None:
                self._cmd_token = int(lease_token)
            if target is not None:
                self._target = target
                self.targets_written.append(target)
                if len(self.targets_written) > self.move_log_limit:
                    del self.targets_written[: len(self.targets_written) - self.move_log_limit]
            if speed is not None:
                self._speed = float(speed)
            if command is not None:
                self._command = int(command)
            if heartbeat_in is not None:
                if self._hb_in_changed_real is None or int(heartbeat_in) != self._heartbeat_in:
                    self._hb_in_changed_real = self.clock.real_now()
                self._heartbeat_in = int(heartbeat_in)
            if seq is not None and seq != self._cmd_seq:
                self._cmd_seq = int(seq)
                self._execute(self._cmd_seq, Command(self._command))

    # --- internals (call with the lock held) ------------------------------------------------
    def _lease_expiry_time(self) -> float | None:
        """Simulated time at which a lease that has run out by now ran out, or None.

        The controller is brought up to date lazily (on the next read or write), so a lease
        that lapsed during a quiet link ended *then*, not at the next access: the axes halt
        where they were at that moment."""
        if not self.lease.owner:
            return None
        late_real = self.clock.real_now() - self.lease.until
        if late_real <= 0.0:
            return None
        return self.clock.now() - self.clock.to_sim(late_real)

    def _request_lease(self, token: int, lease_s: float) -> None:
        """A lease request; a new owner starts its own sequence numbers at 0."""
        before = self.lease.owner
        if self.lease.request(token, lease_s, self.clock.real_now()) and before != token:
            self._cmd_seq = self._ack_seq = self._done_seq = 0
            self._rejected = False
            self._reject_reason = int(RejectReason.NONE)
        if before and not self.lease.owner and self._motion is not None \
                and not self._motion.arrived:
            self._halt("lease released")  # an ownerless robot does not move on

    def _reported(self) -> np.ndarray:
        s = self.settings
        f = self.faults
        if f.nan_joints_move and self._fault_number() >= f.nan_joints_move:
            return np.full(5, np.nan)
        return _quantise(self._true, s.encoder_resolution_mm, s.encoder_resolution_deg)

    def _close_record(self, reason: str, t_end: float, fraction: float) -> None:
        r = self._record
        if r is not None and r.t_end is None:
            r.t_end, r.end_fraction, r.end_reason = float(t_end), float(fraction), reason
        self._record = None

    def _halt(self, reason: str = "stop") -> None:
        """Freeze the axes where they are; the move in progress never completes."""
        m = self._motion
        if m is not None and not m.arrived:
            now = self.clock.now()
            fraction = m.fraction_at(now)
            if m.stop_at_fraction is not None:
                fraction = min(fraction, m.stop_at_fraction)
            self._close_record(reason, now, fraction)
        self._motion = None
        self._in_position = False

    def _execute(self, seq: int, command: Command) -> None:
        self._ack_seq = seq
        self._rejected = False
        self._reject_reason = int(RejectReason.NONE)
        if command == Command.MOVE:
            if self._estop or self._fault_code:
                self._rejected = True
                self._reject_reason = int(
                    RejectReason.ESTOP if self._estop else RejectReason.FAULT
                )
                return
            self._start_move(seq)
        elif command == Command.STOP:
            self._halt("stop")
            self._done_seq = seq
        elif command == Command.RESET_FAULT:
            if self._motion is not None:
                self._halt("reset")
            self._fault_code = 0
            self._estop = False
            self._done_seq = seq
        else:
            self._done_seq = seq

    def _start_move(self, seq: int) -> None:
        s = self.settings
        now = self.clock.now()
        self.moves_accepted += 1
        number = self.moves_accepted - self._fault_move_base
        start = self._true.copy()
        goal = _quantise(self._target.as_array(), s.command_resolution_mm,
                         s.command_resolution_deg)
        sigma = np.array([s.repeatability_mm] * LINEAR_AXES + [s.repeatability_deg] * 2)
        end = goal + self._rng.normal(0.0, 1.0, 5) * sigma
        speed = self._speed
        if s.time_per_move_s > 0.0:
            duration = s.time_per_move_s / speed if np.any(end != start) else 0.0
            profile: Callable[[float], float] = _smooth_profile
        else:
            delta = np.abs(end - start)
            vmax = np.array([s.max_speed_mm_s] * LINEAR_AXES + [s.max_speed_deg_s] * 2) * speed
            acc = np.array([s.accel_mm_s2] * LINEAR_AXES + [s.accel_deg_s2] * 2)
            times = [_trapezoid_time(float(d), float(v), float(a))
                     for d, v, a in zip(delta, vmax, acc, strict=True)]
            k = int(np.argmax(times))
            duration = times[k]
            profile = _trapezoid_profile(float(delta[k]), float(vmax[k]), float(acc[k]), duration)
        if self._motion is not None and not self._motion.arrived:
            self._halt("superseded")
        motion = _Motion(seq=seq, number=number, start=start, end=end, t0=now,
                         duration=duration, profile=profile)
        self._record = MoveRecord(self.moves_accepted, seq, now, tuple(float(v) for v in start),
                                  tuple(float(v) for v in self._target.as_array()),
                                  tuple(float(v) for v in end), float(speed),
                                  token=self._cmd_token)
        self.move_log.append(self._record)
        if len(self.move_log) > self.move_log_limit:
            del self.move_log[: len(self.move_log) - self.move_log_limit]
        f = self.faults
        if f.stall_move and number == f.stall_move:
            motion.stop_at_fraction, motion.stop_kind = f.stall_fraction, "stall"
        elif f.fault_during_move and number == f.fault_during_move:
            motion.stop_at_fraction, motion.stop_kind = f.fault_at_fraction, "fault"
        elif f.estop_during_move and number == f.estop_during_move:
            motion.stop_at_fraction, motion.stop_kind = f.fault_at_fraction, "estop"
        self._motion = motion
        self._in_position = False
        for observer in self.move_observers:
            observer(self.moves_accepted, start.copy(), goal.copy())
        self._advance()

    def _comm_trip_time(self, m: _Motion) -> float | None:
        """Simulated time at which the comm watchdog halts motion ``m``, or None."""
        timeout = self.settings.comm_timeout_s
        if timeout <= 0.0 or self._hb_in_changed_real is None or m.arrived:
            return None
        late_real = self.clock.real_now() - (self._hb_in_changed_real + timeout)
        if late_real < 0.0:
            return None
        t_trip = max(m.t0, self.clock.now() - self.clock.to_sim(late_real))
        if t_trip >= m.t0 + m.duration:
            return None  # the axes had arrived before the link went quiet: nothing to halt
        return t_trip

    def _halt_at(self, m: _Motion, t: float, reason: str) -> None:
        """Motion ``m`` halted at simulated time ``t`` (not before a scripted stop point): the
        axes stay where they were then and the move's record ends there."""
        s = m.fraction_at(t)
        if m.stop_at_fraction is not None:
            s = min(s, m.stop_at_fraction)
        self._true = m.position_at_fraction(s)
        self._close_record(reason, t, s)
        self._motion = None
        self._in_position = False

    def _advance(self) -> None:
        """Bring the state up to clock.now(): whichever of the comm watchdog, the lease's
        expiry, a scripted fault and the arrival came first (in simulated time) decides."""
        m = self._motion
        t_comm = self._comm_trip_time(m) if m is not None else None
        t_lease = self._lease_expiry_time()
        if t_lease is not None and (t_comm is None or t_lease < t_comm):
            self.lease.expire(self.clock.real_now())
            faulted_first = (m is not None and m.stop_at_fraction is not None
                             and m.stop_kind != "stall"
                             and m.time_of_fraction(m.stop_at_fraction) <= t_lease)
            if m is not None and not m.arrived and t_lease < m.t0 + m.duration \
                    and not faulted_first:
                # an ownerless robot does not move on: halted when the lease ran out
                self._halt_at(m, max(t_lease, m.t0), "lease expired")
                return
        if m is None:
            return
        now = self.clock.now()
        if t_comm is not None:
            self._halt_at(m, t_comm, "comm")
            self._fault_code = FAULT_CODE_COMM_LOST
            self.comm_trips += 1
            self.lease.release()  # the master's link is gone: so is its lease
            return
        if m.stop_at_fraction is not None:
            t_stop = m.time_of_fraction(m.stop_at_fraction)
            if now >= t_stop:
                self._true = m.position_at_fraction(m.stop_at_fraction)
                if m.stop_kind == "stall":
                    # The axes hang here, still "moving", and never report in position.
                    self._close_record("stall", t_stop, m.stop_at_fraction)
                    return
                self._close_record(m.stop_kind, t_stop, m.stop_at_fraction)
                self._halt()
                if m.stop_kind == "fault":
                    self._fault_code = self.faults.fault_code
                else:
                    self._estop = True
                return
        if now >= m.t0 + m.duration:
            self._true = m.end.copy()
            if not m.arrived:
                self._close_record("arrived", m.t0 + m.duration, 1.0)
            m.arrived = True
            if now >= m.t0 + m.duration + self.settings.settle_s:
                self._in_position = True
                self._done_seq = m.seq
                self._motion = None
        else:
            self._true = m.position_at_fraction(m.fraction_at(now))

    def __repr__(self) -> str:
        j = self.reported_joints
        axes = ", ".join(f"{n}={getattr(j, n):.4f}" for n in AXIS_NAMES)
        return f"SimRobotController({axes})"


def replace_faults(settings: ControllerSettings, **changes: object) -> ControllerSettings:
    """A copy of ``settings`` with some RobotFaults fields changed (test convenience)."""
    return dataclasses.replace(settings, faults=dataclasses.replace(settings.faults, **changes))
