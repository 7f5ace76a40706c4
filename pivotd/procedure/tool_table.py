"""The tool table as the motion guard sees it (pure): which tools may be mounted, and the
stops of an approach that finds out before any tip comes near the cameras.

Until a job has confirmed the mounted tool (pivotd/procedure/tool_check.py), every tool of
the table is a *candidate*: the guard checks every path with each candidate's nominal TCP
and tip radius (pivotd/procedure/safety.py). A tool whose tip sits lower at the job's first
pose than the named tool's (a longer tool, seen along base z) would drive its tip into the
cell below the cameras if it were mounted, so the approach stops first where the deepest
candidate's tip would be at the first pose's point, looks, and goes on down only past the
tools it has ruled out (:func:`approach_stops`). docs/safety.md, "The mounted tool".
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, RobotGeometry, pivot_position


@dataclass(frozen=True)
class ToolGeometry:
    """One tool of the table: ``tool_id``, nominal TCP (flange -> pivot, flange frame, mm)
    and tip radius (mm; 0: unknown, no radius check, no widening of the keep-outs)."""

    tool_id: int
    nominal_tcp_mm: tuple[float, float, float]
    tip_radius_mm: float = 0.0

    @property
    def tcp(self) -> np.ndarray:
        return np.asarray(self.nominal_tcp_mm, dtype=float)


def table_of(tools: Mapping[int, Any]) -> tuple[ToolGeometry, ...]:
    """The config's tool table (``tools``: id -> ToolConfig) as the guard checks it: every
    tool's nominal TCP and tip radius, by id."""
    return tuple(ToolGeometry(int(k), tuple(float(v) for v in t.nominal_tcp_mm),  # type: ignore
                              float(t.tip_radius_mm)) for k, t in sorted(tools.items()))


def tool_table(named: ToolGeometry, table: Iterable[ToolGeometry] = ()) -> dict[int, ToolGeometry]:
    """The table by tool id with ``named`` in it (its entry replaced by ``named``: a job may
    run with a nominal TCP of its own), the named tool first."""
    out = {named.tool_id: named}
    for tool in table:
        out.setdefault(tool.tool_id, tool)
    return out


@dataclass(frozen=True)
class ApproachStop:
    """One stop of an approach: the flange ``lift_mm`` above the first pose (base +z), where
    the tips of ``expected`` (tool ids) would be at the first pose's point (within the tool
    check's distance); ``expected`` holding the named tool: the last stop, the first pose."""

    lift_mm: float
    expected: tuple[int, ...]


def depth_below_named(first_pose: Joints, tools: dict[int, ToolGeometry], named: int,
                      geometry: RobotGeometry = IDEAL_GEOMETRY) -> dict[int, float]:
    """Per tool: how far its tip is below the named tool's at ``first_pose`` (base z, mm;
    negative: above)."""
    ref = pivot_position(first_pose, tools[named].tcp, geometry)
    return {k: float(ref[2] - pivot_position(first_pose, t.tcp, geometry)[2])
            for k, t in tools.items()}


def approach_stops(first_pose: Joints, tools: dict[int, ToolGeometry], named: int,
                   candidates: Sequence[int], tolerance_mm: float,
                   geometry: RobotGeometry = IDEAL_GEOMETRY) -> list[ApproachStop]:
    """The stops of an approach to ``first_pose`` (the named tool's), deepest first: one per
    group of candidates whose tips are lower than the named tool's by more than
    ``tolerance_mm`` (grouped when within it of each other), then the first pose itself.
    The first stop is the *standoff*: no candidate's tip is lower there than the first
    pose's point."""
    depth = depth_below_named(first_pose, tools, named, geometry)
    deeper = sorted((k for k in candidates if depth[k] > tolerance_mm),
                    key=lambda k: -depth[k])
    stops: list[ApproachStop] = []
    for k in deeper:
        if stops and stops[-1].lift_mm - depth[k] <= tolerance_mm:
            stops[-1] = ApproachStop(stops[-1].lift_mm, (*stops[-1].expected, k))
        else:
            stops.append(ApproachStop(depth[k], (k,)))
    near = tuple(k for k in candidates if abs(depth[k]) <= tolerance_mm)
    stops.append(ApproachStop(0.0, near if named in near else (named, *near)))
    return stops


def standoff_lift_mm(first_pose: Joints, tools: dict[int, ToolGeometry], named: int,
                     geometry: RobotGeometry = IDEAL_GEOMETRY) -> float:
    """How far above the first pose the approach's first stop is (mm, >= 0): the deepest
    tool's depth below the named tool's tip."""
    return max(0.0, *depth_below_named(first_pose, tools, named, geometry).values())
