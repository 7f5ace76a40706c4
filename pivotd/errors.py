"""Typed errors and the documented error codes (docs/error-codes.md).

Every error pivotd reports carries a numeric code: 1xx config, 2xx robot, 3xx camera,
4xx calibration, 5xx safety, 6xx protocol. The same numbers appear in the PLC's ERROR_CODE and
RESULT_CODE registers. Messages say what, where and why in one line.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class PivotdError(Exception):
    """Base of every error pivotd raises on purpose; ``code`` is the documented error code.

    ``details``: JSON-ready figures behind the failure (empty when there are none), for the
    results history and the report of a failed job, as ``JobResult.details`` of a success."""

    code: int = 1

    def __init__(self, message: str, code: int | None = None,
                 details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.details: dict[str, Any] = dict(details) if details else {}


class CliError(PivotdError):
    """Bad command-line input (unreadable file, out-of-range argument)."""

    code = 100


# --- 1xx configuration --------------------------------------------------------------------
class ConfigError(PivotdError):
    """Invalid configuration; the message names the key path and the reason."""

    code = 101


class StateError(ConfigError):
    """The state directory (results history, camera-to-robot transform) cannot be read or
    written."""

    code = 102


# --- 2xx robot ----------------------------------------------------------------------------
class RobotError(PivotdError):
    code = 200


class RobotConnectionLost(RobotError):
    code = 201


class RobotTimeout(RobotError):
    code = 202


class RobotFault(RobotError):
    code = 203


class RobotEStop(RobotError):
    code = 204


class RobotRefused(RobotError):
    """The controller answered a request with a Modbus exception or refused a command."""

    code = 205


class RobotLimitError(RobotError):
    """A target outside the configured joint limits; it was never sent."""

    code = 206


class RobotDoesNotFollowCommand(RobotError):
    """The images disagree with the commanded motion and the robot is the likelier cause:
    both cameras' frames are fresh, show the commanded orientation and agree on the axis
    both see, yet the tool is not where the command put it, or both see it at another
    orientation (pivotd/procedure/motion_cause.py). ``details`` as for 305 plus
    ``likely_cause`` and ``cause_reason``."""

    code = 210


# --- 3xx camera ---------------------------------------------------------------------------
class CameraError(PivotdError):
    code = 300


class CameraConnectionLost(CameraError):
    code = 301


class CameraTimeout(CameraError):
    code = 302


class BadFrame(CameraError):
    """A frame that cannot be measured: blank, saturated, wrong size or type."""

    code = 303


class CameraDriverMissing(CameraError):
    """The driver's optional SDK is not installed."""

    code = 304


# --- fresh frames and the image following the motion (codes 305-309) -------------
class ImageDoesNotFollowRobot(CameraError):
    """The image does not follow the robot: after a commanded move the tool's stem direction
    is not the predicted one, the frame is (nearly) the previous pose's, or a servo move's
    measured shift disagrees with the commanded correction (pivotd/procedure/motion_check.py).

    ``details``: ``pose``, ``view``, ``check`` (stem_direction, unchanged_frame,
    servo_shift), ``predicted_stem_deg`` / ``seen_stem_deg``, the figures of the check and
    ``likely_cause`` / ``cause_reason`` (a camera or undecided; when the robot is the likelier
    side the error is :class:`RobotDoesNotFollowCommand`, 210)."""

    code = 305


class StaleFrame(CameraError):
    """Only frames exposed before the instant they had to follow arrived within the grab's
    timeout: a repeated frame counter, a device timestamp before the trigger, or an image
    older than the robot's in-position (drivers/camera/base.py)."""

    code = 306


# --- 4xx calibration / vision -------------------------------------------------------------
class CalibrationError(PivotdError):
    code = 400


class VisionError(CalibrationError):
    """The image pipeline could not measure the tip (no tool, tip on the border, ...)."""

    code = 401


class DegenerateFit(CalibrationError):
    """A fit refused its input (too few points, collinear, rank deficient)."""

    code = 402


class QualityGateFailed(CalibrationError):
    code = 403


# --- 5xx safety ---------------------------------------------------------------------------
class SafetyError(PivotdError):
    code = 500


# --- 6xx protocol -------------------------------------------------------------------------
class ProtocolError(PivotdError):
    code = 600


# --- appended by the calibration procedure (pivotd/procedure) -------------------------------
class VerifyFailed(CalibrationError):
    """The verify job measured the stored TCP off by more than the configured tolerance.

    ``details`` holds the job's figures (as a passing verify's ``JobResult.details``):
    ``max_offset_mm``, ``rms_offset_mm``, ``offsets_mm``, ``stored_tcp_mm``,
    ``measured_tcp_mm``, ``tcp_error_mm``, ``max_offset_limit_mm`` and every pose."""

    code = 404

    @property
    def max_offset_mm(self) -> float | None:
        """The largest offset measured (mm)."""
        return self.details.get("max_offset_mm")

    @property
    def rms_offset_mm(self) -> float | None:
        """The RMS of the offsets (mm)."""
        return self.details.get("rms_offset_mm")

    @property
    def measured_tcp_mm(self) -> list[float] | None:
        """The TCP the offsets give (flange frame, mm)."""
        return self.details.get("measured_tcp_mm")

    @property
    def stored_tcp_mm(self) -> list[float] | None:
        """The TCP that was checked (flange frame, mm)."""
        return self.details.get("stored_tcp_mm")


class JointLimitExceeded(SafetyError):
    """A move target outside the robot's joint limits; it was never sent."""

    code = 501


class TiltLimitExceeded(SafetyError):
    """A move target tilted beyond the imaging limit; it was never sent."""

    code = 502


class StepLimitExceeded(SafetyError):
    """A servo correction step longer than the largest allowed; it was never sent."""

    code = 503


class DeviationLimitExceeded(SafetyError):
    """A move that would take the tool's pivot too far from the reference point; never sent."""

    code = 504


class ServoIterationsExceeded(SafetyError):
    """The servo loop at one pose needed more moves than allowed."""

    code = 505


class JobTimeout(SafetyError):
    """The job ran longer than its timeout."""

    code = 506


class PlcWatchdogExpired(ProtocolError):
    """The PLC's HEARTBEAT_IN counter did not change within plc.watchdog_s."""

    code = 601


class CommandNotAllowed(ProtocolError):
    """A PackML command that is not allowed in the current state (acknowledged, rejected)."""

    code = 602


class ShuttingDown(ProtocolError):
    """The daemon is shutting down and takes no new commands."""

    code = 603


class PlcServerError(ProtocolError):
    """The PLC Modbus server cannot listen (address in use, bad host, serial port missing)."""

    code = 604


class OpcuaServerError(ProtocolError):
    """The OPC UA server cannot listen (address in use, bad host, unreadable certificates)."""

    code = 605


# --- appended by the motion guard (pivotd/procedure/motion.py) --------------------
class RobotHeartbeatLost(RobotError):
    """The controller's HEARTBEAT register stopped advancing: the controller is frozen or its
    link is stuck (noticed within a second, not at the move timeout)."""

    code = 207


class RobotNotReady(RobotError):
    """Before a move the controller was not connected, not READY, still MOVING, faulted or
    e-stopped; nothing was sent."""

    code = 208


class RobotBusy(RobotError):
    """Another pivotd process (a running ``pivotd run`` of the same state dir) holds the
    robot; the commissioning command did not move it."""

    code = 209


class RobotOwnedElsewhere(RobotError):
    """The robot controller is leased by another master (another pivotd, a CLI on another
    host, a teach pendant program): its ownership lease refuses our commands (STOP works)."""

    code = 211


class NonFiniteValue(SafetyError):
    """A NaN or infinite value where a move, a joint reading, a TCP estimate, a residual or
    the stored camera transform needs a number; nothing was sent."""

    code = 507


class MoveTooLong(SafetyError):
    """A move longer than its kind's limit (``safety.max_move.<kind>``); never sent."""

    code = 508


class KeepInViolation(SafetyError):
    """The tip would leave ``safety.keep_in`` somewhere along the path; never sent."""

    code = 509


class KeepOutViolation(SafetyError):
    """The flange or the tool would touch a ``safety.keep_out`` box along the path; never
    sent."""

    code = 510


class ToolMismatch(SafetyError):
    """The mounted tool is not the tool the job was started for: the tip was not where that
    tool's nominal TCP puts it, or its radius was not the table's; the job stopped where it
    looked and moved no further."""

    code = 511
# --- trustworthy results: 103-104, 405-409 ----------------------------------
class StateDirNotWritable(StateError):
    """The state directory cannot be written (read-only, missing permission, full): found at
    start-up and before every job, before the robot moves."""

    code = 103


class HistoryWriteFailed(StateError):
    """A result could not be appended to the history (disk full, I/O error); the history was
    trimmed back to its last complete record, so nothing earlier is lost."""

    code = 104


class ImplausiblePoses(CalibrationError):
    """The poses cannot determine the TCP reliably: rotation spread too small or the system
    too poorly conditioned (quality.min_rotation_spread_deg, quality.max_condition_number)."""

    code = 405


class ImplausibleResiduals(CalibrationError):
    """The residuals have a structure no real tip can give: identical residuals after large
    reorientations (frames that do not follow the robot) or an exact fit."""

    code = 406


class ToolOutOfSpecification(CalibrationError):
    """A health figure of the tool is beyond the tool table's limits.

    A worn, bent, eccentric or crooked tool. A pivot calibration still succeeds (the verdict
    is reported beside its result: the PLC's tool-health block and status bit 10); the
    verify-health job (5) fails with it. docs/tool-health.md."""

    code = 420


class UncertaintyUnknown(CalibrationError):
    """No uncertainty can be given for the result (no degrees of freedom left, non-finite
    figures), so it is not reported as a success."""

    code = 407
# --- 7xx observability (status page, metrics, MQTT): never stop a calibration -------------
class ObservabilityError(PivotdError):
    """A window into the daemon (status page, metrics, MQTT) failed; calibration goes on."""

    code = 700


class StatusPageError(ObservabilityError):
    """The status page / metrics listener cannot serve (address in use, bad TLS files); the
    daemon runs on without it."""

    code = 700


class MqttUnavailable(ObservabilityError):
    """MQTT is configured but paho-mqtt (the ``mqtt`` extra) is not installed, or its TLS
    files cannot be read; nothing is published."""

    code = 701


class MqttBufferOverflow(ObservabilityError):
    """The MQTT buffer (``mqtt.buffer_max`` results) is full while the broker is away; the
    oldest buffered result was dropped (it stays in the results history)."""

    code = 702
