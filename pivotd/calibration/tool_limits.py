"""The tool-health verdict: a calibration's tool-health figures against the tool table's
limits (pivotd/config.py ``ToolConfig``), separate from the calibration's own result.

A good TCP of a worn tool is still a good TCP: the result code stays 0 and the verdict says
"tool out of specification" (code :data:`TOOL_OUT_OF_SPEC_CODE`, error 420 in
docs/error-codes.md) with every figure that is out and its limit. A figure is out when its
measured value lies beyond the limit (the measured value, not the value less its bound: the
bound is reported beside it, so a cell can see how sure the verdict is).

Limits (mm and deg, as the tool table gives them), all optional: ``tip_radius_tolerance_mm``
(the radius may differ from the table's ``tip_radius_mm`` by this much either way),
``max_roundness_mm``, ``max_stem_angle_deg``, ``max_ball_offset_mm``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pivotd.calibration.tool_health import ToolHealth
from pivotd.errors import ToolOutOfSpecification

TOOL_OUT_OF_SPEC_CODE = ToolOutOfSpecification.code

#: bit per figure in the PLC's HEALTH_OUT register (and the verdict's ``out_bits``)
OUT_BITS: dict[str, int] = {"tip_radius_um": 1, "out_of_roundness_um": 2,
                            "stem_angle_deg": 4, "ball_offset_um": 8}


@dataclass(frozen=True)
class ToolLimits:
    """One tool's limits (mm, deg; None: not checked) and its nominal tip radius (mm)."""

    tip_radius_mm: float
    tip_radius_tolerance_mm: float | None = None
    max_roundness_mm: float | None = None
    max_stem_angle_deg: float | None = None
    max_ball_offset_mm: float | None = None

    @property
    def any(self) -> bool:
        return any(v is not None for v in (self.tip_radius_tolerance_mm, self.max_roundness_mm,
                                           self.max_stem_angle_deg, self.max_ball_offset_mm))

    def as_figures(self) -> dict[str, object]:
        """The limits in the figures' units (um, deg), by figure; a radius limit as
        [low, high]."""
        out: dict[str, object] = {}
        if self.tip_radius_tolerance_mm is not None:
            r, t = 1000.0 * self.tip_radius_mm, 1000.0 * self.tip_radius_tolerance_mm
            out["tip_radius_um"] = [round(r - t, 6), round(r + t, 6)]
        if self.max_roundness_mm is not None:
            out["out_of_roundness_um"] = round(1000.0 * self.max_roundness_mm, 6)
        if self.max_stem_angle_deg is not None:
            out["stem_angle_deg"] = self.max_stem_angle_deg
        if self.max_ball_offset_mm is not None:
            out["ball_offset_um"] = round(1000.0 * self.max_ball_offset_mm, 6)
        return out


@dataclass(frozen=True)
class OutOfSpec:
    """One figure beyond its limit: ``figure`` (a ToolHealth field), its ``value`` and
    ``u95`` (um or deg), the ``limit`` it is beyond (the nearer end for the radius) and a
    one-line ``text``."""

    figure: str
    value: float
    u95: float
    limit: float
    text: str


@dataclass(frozen=True)
class HealthVerdict:
    """``in_spec``: every checked figure within its limit; ``code``: 0 or 420; ``out``: the
    figures that are out; ``limits``: what was checked (figure units); ``message``: one line
    naming each figure that is out and its limit ("" when in specification)."""

    in_spec: bool
    code: int
    out: tuple[OutOfSpec, ...]
    limits: dict[str, object]
    message: str

    @property
    def out_bits(self) -> int:
        bits = 0
        for o in self.out:
            bits |= OUT_BITS[o.figure]
        return bits

    def to_json_dict(self) -> dict[str, object]:
        return {"in_spec": self.in_spec, "code": self.code, "message": self.message,
                "out_bits": self.out_bits, "limits": self.limits,
                "out": [{"figure": o.figure, "value": round(o.value, 6),
                         "u95": round(o.u95, 6), "limit": o.limit, "text": o.text}
                        for o in self.out]}


def judge(health: ToolHealth, limits: ToolLimits) -> HealthVerdict | None:
    """The verdict, or None when the tool has no limits (figures only)."""
    if not limits.any:
        return None
    out: list[OutOfSpec] = []
    if limits.tip_radius_tolerance_mm is not None:
        nominal = 1000.0 * limits.tip_radius_mm
        tol = 1000.0 * limits.tip_radius_tolerance_mm
        r = health.tip_radius_um
        if abs(r - nominal) > tol:
            edge = nominal + math.copysign(tol, r - nominal)
            out.append(OutOfSpec("tip_radius_um", r, health.tip_radius_u95_um, edge,
                                 f"tip radius {r:.1f} um outside {nominal:.1f} +- {tol:g} um"))

    def above(figure: str, u95: str, limit: float | None, label: str, unit: str,
              digits: int) -> None:
        if limit is None:
            return
        value = getattr(health, figure)
        if math.isfinite(value) and value > limit:
            out.append(OutOfSpec(figure, value, getattr(health, u95), limit,
                                 f"{label} {value:.{digits}f} {unit} > {limit:g} {unit}"))

    above("out_of_roundness_um", "out_of_roundness_u95_um",
          None if limits.max_roundness_mm is None else 1000.0 * limits.max_roundness_mm,
          "out-of-roundness", "um", 1)
    above("stem_angle_deg", "stem_angle_u95_deg", limits.max_stem_angle_deg, "stem angle",
          "deg", 3)
    above("ball_offset_um", "ball_offset_u95_um",
          None if limits.max_ball_offset_mm is None else 1000.0 * limits.max_ball_offset_mm,
          "ball offset", "um", 1)
    message = "; ".join(o.text for o in out)
    return HealthVerdict(in_spec=not out, code=TOOL_OUT_OF_SPEC_CODE if out else 0,
                         out=tuple(out), limits=limits.as_figures(),
                         message=("tool out of specification: " + message) if out else "")
