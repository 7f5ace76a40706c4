"""Bounded configuration: what a config may describe at all (checked at load, docs/safety.md).

:func:`check_config_bounds` runs when the daemon config is read (pivotd.config), so a cell
the guard could never run safely fails at ``check-config`` / start-up with its key, not in the
middle of a job:

* every joint limit inside the hard envelope (``ENVELOPE_*`` in pivotd.procedure.config);
* the reference point inside the envelope, inside ``safety.keep_in`` by at least
  ``max_deviation_mm``, and clear of every ``safety.keep_out`` box;
* every tool's nominal TCP a plausible rod (``MIN_TOOL_LENGTH_MM`` .. ``MAX_TOOL_LENGTH_MM``);
* with that TCP at the reference point, the reference pose (tilt 0) and the most tilted pose
  the planner may pick (eight azimuths of its range) inside the joint limits;
* (in ProcedureConfig.validate) the camera-to-robot grid within ``max_deviation_mm``.

:func:`report_controller_limits` runs after the robot connected: an axis where the config's
joint limits are wider than what the controller reported is logged (the guard uses the
intersection either way).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from pivotd.errors import ConfigError
from pivotd.joints import AXIS_NAMES, AXIS_UNITS, Joints
from pivotd.kinematics import DEFAULT_LIMITS, RobotLimits, reorient_about_point
from pivotd.procedure.cell_check import SMALLEST_PLAUSIBLE_SIDE_MM, check_cell
from pivotd.procedure.config import (
    ENVELOPE_AZIMUTH_DEG,
    ENVELOPE_LINEAR_MM,
    ENVELOPE_TILT_DEG,
    MAX_TOOL_LENGTH_MM,
    MIN_TOOL_LENGTH_MM,
    keep_in_about,
)

log = logging.getLogger("pivotd.procedure")


def envelope_problems(limits: RobotLimits) -> list[str]:
    """One message per bound outside the hard envelope."""
    env_lo = [-ENVELOPE_LINEAR_MM] * 3 + [-ENVELOPE_AZIMUTH_DEG, ENVELOPE_TILT_DEG[0]]
    env_hi = [ENVELOPE_LINEAR_MM] * 3 + [ENVELOPE_AZIMUTH_DEG, ENVELOPE_TILT_DEG[1]]
    out = []
    for side, joints in (("lower", limits.lower), ("upper", limits.upper)):
        for name, unit, v, lo, hi in zip(AXIS_NAMES, AXIS_UNITS, joints.as_array(), env_lo,
                                         env_hi, strict=True):
            if not lo <= v <= hi:
                out.append(f"{side}.{name}: {v:g} {unit} is outside the hard envelope "
                           f"{lo:g} .. {hi:g} {unit}")
    return out


def configured_joint_limits(robot: dict[str, Any]) -> RobotLimits:
    """The ``robot.limits`` of the config (ConfigError naming the key), else the defaults."""
    from pivotd.configtools import from_mapping
    from pivotd.drivers.robot.modbus import check_limits_mapping

    raw = robot.get("limits") if isinstance(robot, dict) else None
    if raw is None:
        return DEFAULT_LIMITS
    check_limits_mapping(robot, "robot")
    return from_mapping(RobotLimits, raw, "robot.limits")


def check_config_bounds(config: Any) -> None:
    """ConfigError (naming the key) for a config outside the bounds of the module docstring."""
    limits = configured_joint_limits(config.robot)
    problems = envelope_problems(limits)
    if problems:
        raise ConfigError(f"robot.limits.{problems[0]}")
    cal = config.calibration
    safety = cal.safety
    ref = np.asarray(config.cell.reference_point_mm, dtype=float)
    if not np.all(np.abs(ref) <= ENVELOPE_LINEAR_MM):
        raise ConfigError(f"cell.reference_point_mm: {ref.tolist()} is outside the hard "
                          f"envelope +-{ENVELOPE_LINEAR_MM:g} mm")
    keep_in = safety.keep_in or keep_in_about(tuple(ref))
    if not keep_in.contains(tuple(ref), margin=safety.max_deviation_mm):
        raise ConfigError(
            f"cell.reference_point_mm: {ref.tolist()} is not inside "
            f"calibration.safety.keep_in by calibration.safety.max_deviation_mm "
            f"{safety.max_deviation_mm:g} mm")
    for i, box in enumerate(safety.keep_out):
        lo = np.asarray(box.min_mm) - safety.clearance_mm
        hi = np.asarray(box.max_mm) + safety.clearance_mm
        if np.all(ref >= lo) and np.all(ref <= hi):
            size = np.asarray(box.max_mm) - np.asarray(box.min_mm)
            hint = (f" (every side below {SMALLEST_PLAUSIBLE_SIDE_MM:g} mm: given in m or cm?)"
                    if np.all(size < SMALLEST_PLAUSIBLE_SIDE_MM) else "")
            raise ConfigError(f"calibration.safety.keep_out[{i}]: box {box.name!r} holds the "
                              f"reference point {ref.tolist()}{hint}")
    tilts = sorted({0.0, float(cal.planner.tilt_range_deg[1])})
    a_lo, a_hi = cal.planner.azimuth_range_deg
    azimuths = np.linspace(a_lo, a_hi, 8)
    for tool_id, tool in sorted(config.tools.items()):
        tcp = np.asarray(tool.nominal_tcp_mm, dtype=float)
        length = float(np.linalg.norm(tcp))
        key = f"tools.{tool_id}.nominal_tcp_mm"
        if not MIN_TOOL_LENGTH_MM <= length <= MAX_TOOL_LENGTH_MM:
            raise ConfigError(f"{key}: {tcp.tolist()} is {length:.1f} mm from the flange; a "
                              f"rod tool is {MIN_TOOL_LENGTH_MM:g} .. {MAX_TOOL_LENGTH_MM:g} mm")
        for tilt in tilts:
            for az in (azimuths if tilt else [cal.planner.reference_azimuth_deg]):
                joints = reorient_about_point(tcp, ref, float(az), tilt, config.cell.geometry)
                bad = limits.violations(joints)
                if bad:
                    raise ConfigError(
                        f"{key}: with this TCP at cell.reference_point_mm (azimuth {az:g}, "
                        f"tilt {tilt:g} deg) the robot is outside its joint limits: {bad[0]}")
    # the cell: keep-outs clear of every tool at its reference pose, the standoff in the
    # keep-in (pivotd/procedure/cell_check.py)
    check_cell(config)


def report_controller_limits(configured: RobotLimits, reported: Any) -> list[str]:
    """Log (warning) and return one line per bound where the config is wider than the
    controller's reported limits (``reported``: a ControllerLimits or None)."""
    if reported is None:
        return []
    lines = []
    for name, unit, c_lo, c_hi, r_lo, r_hi in zip(
            AXIS_NAMES, AXIS_UNITS, configured.lower.as_array(), configured.upper.as_array(),
            Joints.as_array(reported.lower), Joints.as_array(reported.upper), strict=True):
        if c_lo < r_lo - 1e-9:
            lines.append(f"robot.limits.lower.{name}: {c_lo:g} {unit} is wider than the "
                         f"controller's {r_lo:g} {unit}")
        if c_hi > r_hi + 1e-9:
            lines.append(f"robot.limits.upper.{name}: {c_hi:g} {unit} is wider than the "
                         f"controller's {r_hi:g} {unit}")
    for line in lines:
        log.warning("%s; the guard uses the controller's", line)
    return lines
