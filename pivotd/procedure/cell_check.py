"""check-config knows the cell (pure): the keep-out boxes against the tools at the reference
pose and at home, boxes of an implausible size or place, and the approach standoff inside
the keep-in. Errors are ConfigErrors naming the key (exit 2); warnings are lines for
``pivotd check-config`` to print. docs/safety.md, "Bounded configuration".
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pivotd.errors import ConfigError
from pivotd.joints import Joints
from pivotd.kinematics import forward, reorient_about_point
from pivotd.procedure.config import keep_in_about
from pivotd.procedure.path import segments_hit_box
from pivotd.procedure.tool_table import approach_stops, table_of

#: a keep-out box none of whose sides reaches this (mm) is implausibly small for a camera,
#: a backlight or a fixture: most likely given in m or cm
SMALLEST_PLAUSIBLE_SIDE_MM = 5.0


def _fmt(v: Any) -> str:
    return "(" + ", ".join(f"{float(a):.1f}" for a in v) + ")"


def check_keep_out_clear_of_tools(config: Any, joints: Joints, where: str) -> None:
    """ConfigError if a keep-out box (grown by the clearance) covers the flange or the stem
    of any tool of the table at ``joints`` (``where``: "the reference pose", "home")."""
    safety = config.calibration.safety
    geometry = config.cell.geometry
    pose = forward(joints, geometry)
    flange = pose[:3, 3]
    for tool_id, tool in sorted(config.tools.items()):
        tip = pose[:3, :3] @ np.asarray(tool.nominal_tcp_mm, float) + flange
        for i, box in enumerate(safety.keep_out):
            grow = safety.clearance_mm + float(tool.tip_radius_mm)
            lo = np.asarray(box.min_mm, float) - grow
            hi = np.asarray(box.max_mm, float) + grow
            if segments_hit_box(flange[None, :], tip[None, :], lo, hi)[0]:
                raise ConfigError(
                    f"calibration.safety.keep_out[{i}]: box {box.name!r} covers the flange or "
                    f"the stem of tool {tool_id} at {where} (flange {_fmt(flange)}, tip "
                    f"{_fmt(tip)} mm, with clearance_mm {safety.clearance_mm:g}): no move "
                    "would be possible")


def check_reference_pose(config: Any) -> None:
    """Every tool's reference pose (its TCP at the reference point, tilt 0, the planner's
    reference azimuth) clear of the keep-out boxes."""
    ref = np.asarray(config.cell.reference_point_mm, float)
    az = float(config.calibration.planner.reference_azimuth_deg)
    for tool_id, tool in sorted(config.tools.items()):
        joints = reorient_about_point(np.asarray(tool.nominal_tcp_mm, float), ref, az, 0.0,
                                      config.cell.geometry)
        check_keep_out_clear_of_tools(config, joints, f"tool {tool_id}'s reference pose")


def check_standoff_in_keep_in(config: Any) -> None:
    """For every tool the PLC may name: its approach's pre-pose (the standoff, where the
    deepest tool of the table would have its tip at the reference point, plus
    ``approach_clearance_mm``) inside the keep-in."""
    safety = config.calibration.safety
    ref = np.asarray(config.cell.reference_point_mm, float)
    keep_in = safety.keep_in or keep_in_about(tuple(ref))
    az = float(config.calibration.planner.reference_azimuth_deg)
    table = {t.tool_id: t for t in table_of(config.tools)}
    for tool_id, tool in sorted(table.items()):
        first = reorient_about_point(tool.tcp, ref, az, 0.0, config.cell.geometry)
        stops = approach_stops(first, table, tool_id, tuple(table),
                               safety.tool_check.max_tip_error_mm, config.cell.geometry)
        lift = stops[0].lift_mm
        pre = ref + np.array([0.0, 0.0, lift + safety.approach_clearance_mm])
        if not keep_in.contains(tuple(pre)):
            deepest = ", ".join(str(k) for k in stops[0].expected)
            raise ConfigError(
                f"calibration.safety.keep_in: does not contain the approach standoff of tool "
                f"{tool_id}: its tip {lift:g} mm above the reference point (where tool "
                f"{deepest}'s tip would be at it) plus approach_clearance_mm "
                f"{safety.approach_clearance_mm:g}, at {_fmt(pre)} mm")


def check_cell(config: Any) -> None:
    """The errors of this module (called with the config's bounds at every load)."""
    check_reference_pose(config)
    check_standoff_in_keep_in(config)


def implausible_keep_out(config: Any, limits: Any) -> list[str]:
    """Warnings for keep-out boxes of an implausible size or place: every side below
    SMALLEST_PLAUSIBLE_SIDE_MM, or entirely outside what any tool of the table can reach
    within the joint limits (the linear axes' box grown by the longest tool)."""
    safety = config.calibration.safety
    lin = config.cell.geometry.linear_matrix()
    lo_q, hi_q = limits.lower.as_array()[:3], limits.upper.as_array()[:3]
    corners = np.array([[a, b, c] for a in (lo_q[0], hi_q[0]) for b in (lo_q[1], hi_q[1])
                        for c in (lo_q[2], hi_q[2])]) @ lin.T
    reach = max((float(np.linalg.norm(t.nominal_tcp_mm)) for t in config.tools.values()),
                default=0.0)
    for o in (config.cell.geometry.after_linear, config.cell.geometry.after_azimuth,
              config.cell.geometry.after_tilt):
        reach += float(np.linalg.norm(o.translation_mm))
    work_lo, work_hi = corners.min(axis=0) - reach, corners.max(axis=0) + reach
    out = []
    for i, box in enumerate(safety.keep_out):
        lo, hi = np.asarray(box.min_mm, float), np.asarray(box.max_mm, float)
        size = hi - lo
        key = f"calibration.safety.keep_out[{i}]"
        if np.all(size < SMALLEST_PLAUSIBLE_SIDE_MM):
            out.append(f"{key}: box {box.name!r} is {size[0]:g} x {size[1]:g} x {size[2]:g} mm, "
                       f"every side below {SMALLEST_PLAUSIBLE_SIDE_MM:g} mm: given in m or cm?")
        elif np.any(lo > work_hi) or np.any(hi < work_lo):
            out.append(f"{key}: box {box.name!r} {_fmt(lo)} .. {_fmt(hi)} mm is entirely "
                       f"outside what the robot can reach with any tool, {_fmt(work_lo)} .. "
                       f"{_fmt(work_hi)} mm: given in m or cm?")
    return out
