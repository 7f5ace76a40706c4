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
