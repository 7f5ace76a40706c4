"""Settings of the calibration jobs: the ``calibration:`` section of the daemon config.

Frozen dataclasses read by :func:`pivotd.configtools.from_mapping`; every numeric field has
``min`` / ``max`` metadata so a bad value is refused with its key path, e.g.
``calibration.safety.max_tilt_deg: 70.0 deg is above the maximum 61.0 deg``. Units: mm for lengths,
deg for angles, s for times; each field's docstring-like ``doc`` says which.

Example (YAML, every key optional)::

    calibration:
      poses: 8
      servo_tolerance_mm: 0.010
      difference_mode: bottom
      reestimate_after_poses: 4
      quality: {max_u95_mm: 0.050}
      safety: {max_tilt_deg: 50, max_step_mm: 2.5, job_timeout_s: 300}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pivotd.errors import ConfigError
from pivotd.procedure.motion_check import MotionCheckConfig

#: The imaging limit: above this tilt the tip is no longer imaged reliably (thesis 6.2).
IMAGING_TILT_LIMIT_DEG = 50.0


def _f(default: object, doc: str, **bounds: float) -> object:
    """A dataclass field with its one-line doc and inclusive bounds."""
    meta: dict[str, object] = {"doc": doc}
    meta.update(bounds)
    return field(default=default, metadata=meta)


#: The hard envelope no config can exceed (docs/safety.md). Joint limits, the reference
#: point, the keep-in and keep-out zones must lie inside it; a tool's nominal TCP must be a
#: plausible rod length; speeds cannot be set above these.
ENVELOPE_LINEAR_MM = 1000.0
ENVELOPE_AZIMUTH_DEG = 360.0
ENVELOPE_TILT_DEG = (-5.0, 90.0)
MIN_TOOL_LENGTH_MM = 5.0
MAX_TOOL_LENGTH_MM = 500.0
ENVELOPE_SPEED_MM_S = 250.0
ENVELOPE_SPEED_DEG_S = 180.0

MOVE_KINDS = ("approach", "reorient", "servo", "grid", "retreat", "manual")


@dataclass(frozen=True)
class ZoneBox:
    """An axis-aligned box in the robot base frame (mm), e.g. a camera body or a backlight."""

    name: str = _f("box", "a label for messages and logs")
    min_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "lower corner (x, y, z), base frame (mm)",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)
    max_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "upper corner (x, y, z), base frame (mm)",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)

    def validate(self) -> None:
        for axis, lo, hi in zip("xyz", self.min_mm, self.max_mm, strict=True):
            if not lo < hi:
                raise ConfigError(f"min_mm: {axis} {lo} must be below max_mm {axis} {hi}")


@dataclass(frozen=True)
class KeepIn:
    """Where the tool's tip (nominal TCP) may be, base frame (mm): a box (``min_mm`` ..
    ``max_mm``) or a sphere (``centre_mm``, ``radius_mm``)."""

    shape: Literal["box", "sphere"] = _f("box", "box or sphere", choices=("box", "sphere"))
    min_mm: tuple[float, float, float] = _f(
        (-44.0, -44.0, -19.0), "box: lower corner (x, y, z), base frame (mm)",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)
    max_mm: tuple[float, float, float] = _f(
        (44.0, 44.0, 149.0), "box: upper corner (x, y, z), base frame (mm)",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)
    centre_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "sphere: centre, base frame (mm)",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)
    radius_mm: float = _f(40.0, "sphere: radius (mm)", min=1.0, max=ENVELOPE_LINEAR_MM)

    def validate(self) -> None:
        if self.shape == "box":
            for axis, lo, hi in zip("xyz", self.min_mm, self.max_mm, strict=True):
                if not lo < hi:
                    raise ConfigError(f"min_mm: {axis} {lo} must be below max_mm {axis} {hi}")

    def contains(self, point: tuple[float, float, float] | list[float], margin: float = 0.0
                 ) -> bool:
        """True if ``point`` is inside, at least ``margin`` mm from the boundary."""
        p = [float(v) for v in point]
        if self.shape == "sphere":
            d = sum((a - b) ** 2 for a, b in zip(p, self.centre_mm, strict=True)) ** 0.5
            return d <= self.radius_mm - margin
        return all(lo + margin <= v <= hi - margin
                   for v, lo, hi in zip(p, self.min_mm, self.max_mm, strict=True))


#: the default keep-in about the reference point r when ``safety.keep_in`` is not given:
#: [r - lower, r + upper] per axis (mm): the cameras' working gap and the space above it
DEFAULT_KEEP_IN_MM = ((44.0, 44.0, 19.0), (44.0, 44.0, 149.0))


def keep_in_about(reference_point_mm: tuple[float, float, float] | list[float]) -> KeepIn:
    """The default keep-in box about the reference point (DEFAULT_KEEP_IN_MM)."""
    lo, hi = DEFAULT_KEEP_IN_MM
    r = [float(v) for v in reference_point_mm]
    return KeepIn("box", tuple(a - b for a, b in zip(r, lo, strict=True)),  # type: ignore
                  tuple(a + b for a, b in zip(r, hi, strict=True)))  # type: ignore[arg-type]


#: the simulated cell's obstacles (config/scenes/default.yaml ``obstacles``) grown by 2 mm:
#: the x camera on -y and its backlight on +y, the y camera on -x and its backlight on +x
SIM_CELL_KEEP_OUT: tuple[ZoneBox, ...] = (
    ZoneBox("camera x", (-37.0, -252.0, -37.0), (37.0, -68.0, 37.0)),
    ZoneBox("backlight x", (-42.0, 58.0, -37.0), (42.0, 77.0, 37.0)),
    ZoneBox("camera y", (-252.0, -37.0, -37.0), (-68.0, 37.0, 37.0)),
    ZoneBox("backlight y", (58.0, -42.0, -37.0), (77.0, 42.0, 37.0)),
)


@dataclass(frozen=True)
class MoveLength:
    """Longest move of one kind: linear axes' 3-D travel (mm) and rotary travel (deg,
    |d azimuth| + |d tilt|)."""

    mm: float = _f(100.0, "longest linear travel (mm)", min=0.0, max=2 * ENVELOPE_LINEAR_MM)
    deg: float = _f(90.0, "longest rotary travel, |d azimuth| + |d tilt| (deg)",
                    min=0.0, max=1080.0)


@dataclass(frozen=True)
class MoveLengths:
    """Per move kind the longest move (mm, deg). Servo moves are also bounded by
    ``max_step_mm``; servo and grid moves never rotate."""

    approach: MoveLength = _f(MoveLength(400.0, 720.0), "first approach and its descent")
    reorient: MoveLength = _f(MoveLength(250.0, 200.0), "reorientation about the pivot")
    # linear-only kinds: 0.05 deg is the robot's positioning noise in the reported angles
    servo: MoveLength = _f(MoveLength(2.5, 0.05), "servo correction (linear only)")
    grid: MoveLength = _f(MoveLength(10.0, 0.05), "camera-to-robot grid move (linear only)")
    retreat: MoveLength = _f(MoveLength(200.0, 0.05), "retreat / lift (linear only)")
    manual: MoveLength = _f(MoveLength(400.0, 720.0), "`pivotd robot move` (commissioning)")


#: the default cell floor (``safety.floor_z_mm`` null): this far below the reference point
#: (mm). The simulated cell's table is there (config/scenes/default.yaml: the physical
#: keep-in's lower z); 11 mm below the default keep-in, so a correct tool never comes near it
DEFAULT_FLOOR_BELOW_REFERENCE_MM = 30.0


@dataclass(frozen=True)
class ToolCheck:
    """How a job confirms the mounted tool before it moves near the cameras (docs/safety.md):
    the tip seen where the named tool's nominal TCP puts it and its radius the table's."""

    max_tip_error_mm: float = _f(
        2.5, "the tip must be seen within this distance of where the named tool's nominal TCP "
        "puts it (mm); two tools of the table whose tips differ by less cannot be told apart",
        min=0.05, max=20.0)
    radius_tolerance: float = _f(
        0.2, "the measured tip radius may differ from the table's tip_radius_mm by this "
        "fraction of it", min=0.01, max=1.0)
    empty_dark_fraction: float = _f(
        0.002, "a view is empty (no tool in it) when less than this fraction of its pixels "
        "is dark", min=0.0, max=0.1)


@dataclass(frozen=True)
class SafetyLimits:
    """Limits checked before every move; a move outside them is never sent (5xx errors).

    The robot's joint limits (robot config, intersected with the limits the controller
    reports at connect) are checked as well; these are tighter limits of the procedure.
    ``keep_in`` / ``keep_out`` are in the robot base frame (mm); the shipped config
    (config/pivotd.yaml) gives the simulated cell's (config/scenes/default.yaml), a real cell
    must describe its own (docs/safety.md).
    """

    max_tilt_deg: float = _f(
        IMAGING_TILT_LIMIT_DEG, "largest tilt commanded by any job (deg; imaging limit)",
        min=0.0, max=61.0)
    max_step_mm: float = _f(
        2.5, "largest single servo correction step, 3-D length (mm)", min=0.001, max=20.0)
    max_deviation_mm: float = _f(
        3.0, "largest distance of the tool's nominal pivot at any move target from the "
        "cell's reference point (mm)", min=0.01, max=50.0)
    max_servo_iterations: int = _f(
        6, "most servo moves at one pose before the job fails", min=1, max=100)
    job_timeout_s: float = _f(
        600.0, "longest a job may run, wall clock (s)", min=1.0, max=86400.0)
    keep_in: KeepIn | None = _f(
        None, "where the tip (nominal TCP) may be along every path; null: the box "
        "DEFAULT_KEEP_IN_MM about cell.reference_point_mm")
    keep_out: tuple[ZoneBox, ...] = _f(
        (), "boxes the flange and the tool never touch (cameras, backlights, fixtures); base "
        "frame (mm). Empty: none known (logged at start-up; describe them for a real cell)")
    clearance_mm: float = _f(
        4.0, "the flange and the tool keep at least this far from every keep-out box (mm)",
        min=0.0, max=100.0)
    max_move: MoveLengths = _f(MoveLengths(), "longest move per kind (mm, deg)")
    max_speed_mm_s: float = _f(
        50.0, "fastest linear axis speed commanded (mm/s)", min=0.1, max=ENVELOPE_SPEED_MM_S)
    max_speed_deg_s: float = _f(
        30.0, "fastest rotary axis speed commanded (deg/s)", min=0.1,
        max=ENVELOPE_SPEED_DEG_S)
    near_reference_mm: float = _f(
        20.0, "a move whose tip comes within this distance of the reference point (mm) is "
        "near the cameras and runs at the near_speed caps", min=0.0, max=500.0)
    near_speed_mm_s: float = _f(
        20.0, "linear axis speed cap near the cameras (mm/s)", min=0.1,
        max=ENVELOPE_SPEED_MM_S)
    near_speed_deg_s: float = _f(
        20.0, "rotary axis speed cap near the cameras (deg/s)", min=0.1,
        max=ENVELOPE_SPEED_DEG_S)
    floor_z_mm: float | None = _f(
        None, "the cell floor (base z, mm): no point of the flange or of any tool of the "
        "table below it (a keep-out grown by clearance_mm); null: "
        "DEFAULT_FLOOR_BELOW_REFERENCE_MM below cell.reference_point_mm",
        min=-ENVELOPE_LINEAR_MM, max=ENVELOPE_LINEAR_MM)
    tool_check: ToolCheck = _f(ToolCheck(), "confirming the mounted tool (mm, fraction)")
    approach_clearance_mm: float = _f(
        10.0, "a job's first approach stops this far above (base +z) its first pose, then "
        "descends (mm)", min=0.0, max=200.0)
    descent_speed_mm_s: float = _f(
        5.0, "speed of that descent (mm/s)", min=0.1, max=ENVELOPE_SPEED_MM_S)

    def validate(self) -> None:
        if self.near_speed_mm_s > self.max_speed_mm_s:
            raise ConfigError(f"near_speed_mm_s: {self.near_speed_mm_s} is above "
                              f"max_speed_mm_s {self.max_speed_mm_s}")
        if self.near_speed_deg_s > self.max_speed_deg_s:
            raise ConfigError(f"near_speed_deg_s: {self.near_speed_deg_s} is above "
                              f"max_speed_deg_s {self.max_speed_deg_s}")


@dataclass(frozen=True)
class QualityGate:
    """Acceptance of a TCP solution (pivot job); pivotd/calibration/plausibility.py.

    The gate is expressed against what the process needs: ``max_u95_mm``, the largest accepted
    95 % bound on the 3-D TCP error (from the solve's covariance scaled by the observed
    residuals, pivotd/calibration/uncertainty.py); above it: error 403. Plausibility: rotation
    spread and conditioning of the poses (405), identical residuals after reorientation (406),
    no uncertainty (407); rank deficiency stays 402. ``max_rms_mm`` / ``max_distance_mm``
    (per-pose 3-D RMS of |R_i tcp + t_i - pivot| and the largest distance) are optional extra
    limits, off by default: a fixed RMS says little about the TCP's error on a real robot.
    """

    singular_value_threshold: float = _f(
        0.01, "singular values of the stacked system below this count as zero (rank test)",
        min=0.0, max=10.0)
    min_rotation_spread_deg: float = _f(
        15.0, "smallest accepted rotation spread of the poses (deg)", min=0.0, max=120.0)
    max_u95_mm: float = _f(
        0.050, "largest accepted 95 % bound on the 3-D TCP error (mm): what the process "
        "needs (the realistic scene gives ~0.01-0.02)", min=0.0, max=10.0)
    max_condition_number: float = _f(
        100.0, "largest accepted condition number of the stacked system (the 8-pose plan "
        "gives ~3)", min=1.0, max=1e6)
    min_residual_spread_mm: float = _f(
        5e-5, "the measured residuals of the reoriented poses must differ by at least this "
        "(mm; identical residuals mean frames that do not follow the robot)",
        min=0.0, max=0.01)
    reorientation_deg: float = _f(
        10.0, "a pose this far (deg) from the reference counts as reoriented for the residual "
        "check", min=0.0, max=180.0)
    max_rms_mm: float | None = _f(
        None, "optional: largest accepted per-pose 3-D RMS residual (mm); null: off",
        min=0.0, max=10.0)
    max_distance_mm: float | None = _f(
        None, "optional: largest accepted single-pose residual distance (mm); null: off",
        min=0.0, max=10.0)


@dataclass(frozen=True)
class UncertaintyBudgetSettings:
    """The Type B terms of the bound (``uncertainty.budget``, pivotd/calibration/budget.py,
    docs/uncertainty.md): what the images cannot observe, as standard uncertainties (1 sigma).
    null (the default): not given, the bound assumes it exact and the report names it. From a
    data sheet's limit a (maximum permissible error): a / sqrt(3); from a laser or
    artefact check's expanded uncertainty U (k = 2): U / 2."""

    robot_linear_scale_ppm: tuple[float, float, float] | None = _f(
        None, "standard uncertainty of the scale of the robot's linear axes x, y, z (ppm: "
        "1000 = 0.1 %, 1 um per mm); null: assumed exact", min=0.0, max=10000.0)
    robot_azimuth_zero_deg: float | None = _f(
        None, "standard uncertainty of the azimuth axis' zero offset (deg); null: assumed "
        "exact", min=0.0, max=1.0)
    robot_tilt_zero_deg: float | None = _f(
        None, "standard uncertainty of the tilt axis' zero offset (deg); null: assumed exact",
        min=0.0, max=1.0)
    robot_backlash_mm: tuple[float, float, float] | None = _f(
        None, "full backlash (play) of the linear axes x, y, z (mm, a reversal test): each "
        "pose is corrected by half of it against the side its axis last moved from, 25 % of "
        "the correction stays in the bound; null: assumed none", min=0.0, max=1.0)
    robot_backlash_deg: tuple[float, float] | None = _f(
        None, "full backlash (play) of the rotary axes azimuth, tilt (deg): corrected as "
        "robot_backlash_mm, through each pose's Jacobian; null: assumed none", min=0.0, max=1.0)
    camera_scale_ppm: float | None = _f(
        None, "standard uncertainty of the cameras' scale (PPMM) while the camera-to-robot "
        "mapping is the nominal one (ppm); null: assumed exact", min=0.0, max=100000.0)


@dataclass(frozen=True)
class UncertaintySettings:
    """How the pivot job states the uncertainty of its TCP (pivotd/calibration/uncertainty.py).

    The statistical part comes from the solve's covariance scaled by the observed residuals;
    ``systematic_u95_mm`` is the error no residual can show (GUM type B): the image
    pipeline's bias along the tool axis, validated on the simulated cell by
    benchmarks/calibration.py (largest TCP error 2 um with a robot whose error the encoders
    see), combined in quadrature. ``weighted``: also estimate the robot's unobserved rotary
    error as a second noise component and weight the poses by it (generalised least squares;
    off: plain least squares).
    """

    systematic_u95_mm: float = _f(
        0.002, "95 % bound of the error the residuals cannot show (mm; the vision's validated "
        "bias)", min=0.0, max=1.0)
    weighted: bool = _f(
        True, "estimate the rotary-axis error from the residuals and weight the poses by it")
    confidence: float = _f(0.95, "confidence of the bound tcp_u95_mm", min=0.5, max=0.999)
    budget: UncertaintyBudgetSettings = field(
        default_factory=UncertaintyBudgetSettings,
        metadata={"doc": "Type B terms of the bound (what the images cannot observe)"})


@dataclass(frozen=True)
class PlannerSettings:
    """Where the pivot job's orientations may lie (the planner picks K of them)."""

    reference_azimuth_deg: float = _f(
        0.0, "azimuth of the reference pose (tilt 0) (deg)", min=-360.0, max=360.0)
    azimuth_range_deg: tuple[float, float] = _f(
        (-180.0, 180.0), "azimuth range of the planned orientations (deg)",
        min=-360.0, max=360.0)
    tilt_range_deg: tuple[float, float] = _f(
        (0.0, 45.0), "tilt range of the planned orientations (deg); holds the reference tilt 0",
        min=0.0, max=61.0)

    def validate(self) -> None:
        for name in ("azimuth_range_deg", "tilt_range_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"{name}: lower {lo} is above upper {hi}")


@dataclass(frozen=True)
class CameraToRobotSettings:
    """The camera-to-robot job: a grid of small linear moves about the reference point."""

    step_mm: float = _f(0.5, "grid spacing along each robot axis (mm)", min=0.01, max=2.0)
    points_per_axis: int = _f(3, "grid points along each axis (points^3 poses)", min=2, max=7)
    tilt_deg: float = _f(0.0, "tilt of the tool during the grid (deg)", min=0.0, max=50.0)
    max_rms_mm: float = _f(
        0.005, "largest accepted RMS of the affine fit's residuals (mm)", min=0.0, max=1.0)


@dataclass(frozen=True)
class VerifySettings:
    """The verify job: how far the stored TCP is off, measured at a few orientations."""

    orientations_deg: tuple[tuple[float, float], ...] = _f(
        ((0.0, 30.0), (120.0, 30.0), (240.0, 30.0)),
        "(azimuth, tilt) pairs measured after the reference pose (deg)", min=-360.0, max=360.0)
    max_offset_mm: float = _f(
        0.020, "largest accepted offset of the pivot at any orientation (mm); beyond it the "
        "job fails with error 404", min=0.0, max=10.0)


@dataclass(frozen=True)
class RepeatabilitySettings:
    """The repeatability job: N image pairs at one pose (thesis Tables 1-2)."""

    pairs: int = _f(10, "image pairs grabbed at the pose", min=2, max=1000)
    azimuth_deg: float = _f(0.0, "azimuth of the pose (deg)", min=-360.0, max=360.0)
    tilt_deg: float = _f(0.0, "tilt of the pose (deg)", min=0.0, max=50.0)


@dataclass(frozen=True)
class TipWindowSettings:
    """``calibration.tip_window``: locate each grab in a window around the predicted tip
    (pivotd/procedure/tip_tracker.py); the full frame when the window's result is refused."""

    enabled: bool = _f(True, "locate in a window around the predicted tip")
    tcp_uncertainty_mm: float = _f(
        1.5, "bound of the TCP estimate's error before the first full solve (mm): sizes the "
        "windows of the first poses", min=0.0, max=50.0)
    min_uncertainty_px: float = _f(
        12.0, "least uncertainty of a predicted tip centre (px)", min=0.0, max=2000.0)
    mapping_error: float = _f(
        0.03, "relative error of the mapping from robot mm to image px (nominal PPMM, axis "
        "misalignment)", min=0.0, max=1.0)
    align_px: int = _f(16, "window edges on multiples of this (px): camera offset increments",
                       min=1, max=256)
    on_camera: bool = _f(
        False, "set the window on the cameras that can (fewer bytes per grab; a refused "
        "window is cut in memory; the motion check judges the windows)")
    camera_stem_radii: float = _f(
        1.0, "with on_camera: the window reaches this many tip radii farther along the stem, "
        "so that the motion check sees enough stem beside the ball to measure its direction",
        min=0.0, max=20.0)


@dataclass(frozen=True)
class ProcedureConfig:
    """Settings of every calibration job (the daemon config's ``calibration:`` section).

    Servo policy of the pivot job: at each pose the pivot's offset from the reference (the
    residual) is measured; when every axis is within ``correct_within_mm`` the pose is
    accepted as it is and the residual corrects it in the solve (no move). Otherwise the
    linear axes move by the measured difference and the pair is grabbed again, until every
    axis is within ``correct_within_mm`` (the thesis procedure: within
    ``servo_tolerance_mm``, and with ``residual_correction`` off the residual is ignored).
    """

    poses: int = _f(8, "orientations K of the pivot job, the reference pose included",
                    min=4, max=64)
    servo_tolerance_mm: float = _f(
        0.010, "servo tolerance on every axis (mm; thesis: 10 um)", min=0.0005, max=1.0)
    correct_within_mm: float = _f(
        0.030, "residual (per axis, mm) accepted without moving and corrected in the solve; "
        "at least servo_tolerance_mm (30 um: a robot whose unobserved repeatability is ~5 um "
        "cannot servo every axis into 10 um reliably, scenes/realistic.yaml)",
        min=0.0005, max=1.0)
    residual_correction: bool = _f(
        True, "correct each pose by its measured residual in the solve")
    difference_mode: Literal["bottom", "centre"] = _f(
        "bottom", "the circle point compared: bottom (thesis' better) or centre",
        choices=("bottom", "centre"))
    reestimate_after_poses: int = _f(
        4, "re-solve the TCP once this many poses are recorded, and after every later pose "
        "(0: never)", min=0, max=64)
    update_before_reestimate: bool = _f(
        True, "before the full re-estimate, update the TCP estimate after every pose from "
        "the poses so far (minimum-norm least squares)")
    tcp_method: Literal["stacked", "pairwise"] = _f(
        "stacked", "TCP formulation", choices=("stacked", "pairwise"))
    outlier_rejection: Literal["none", "sigma", "ransac"] = _f(
        "none", "outlier rejection of the final solve", choices=("none", "sigma", "ransac"))
    speed: float = _f(1.0, "move speed, fraction of the robot's configured maximum",
                      min=0.01, max=1.0)
    move_timeout_s: float = _f(30.0, "longest single move (s)", min=0.1, max=600.0)
    grab_timeout_s: float = _f(2.0, "longest single grab (s)", min=0.05, max=60.0)
    quality: QualityGate = field(default_factory=QualityGate, metadata={"doc": "quality gate"})
    uncertainty: UncertaintySettings = field(
        default_factory=UncertaintySettings, metadata={"doc": "uncertainty of the TCP"})
    planner: PlannerSettings = field(default_factory=PlannerSettings,
                                     metadata={"doc": "orientation planning"})
    camera_to_robot: CameraToRobotSettings = field(
        default_factory=CameraToRobotSettings, metadata={"doc": "camera-to-robot job"})
    verify: VerifySettings = field(default_factory=VerifySettings,
                                   metadata={"doc": "verify job"})
    repeatability: RepeatabilitySettings = field(
        default_factory=RepeatabilitySettings, metadata={"doc": "repeatability job"})
    safety: SafetyLimits = field(default_factory=SafetyLimits,
                                 metadata={"doc": "safety limits"})
    start_tcp: Literal["calibrated", "nominal"] = _f(
        "calibrated", "the pivot job's first TCP estimate: the tool's last calibration where "
        "there is one (its poses then land within correct_within_mm: no servo moves), else "
        "the nominal TCP; nominal: always the tool table's", choices=("calibrated", "nominal"))
    see_while_moving: bool = _f(
        True, "where the next pose does not depend on this pose's images (the reference "
        "pair; a pose expected to need no servo move), start the next move once the pair is "
        "grabbed and measure it during the move")
    tip_window: TipWindowSettings = field(
        default_factory=TipWindowSettings,
        metadata={"doc": "tip window: locate around the predicted tip"})
    # fresh frames and the image-follows-the-motion checks
    motion_check: MotionCheckConfig = field(
        default_factory=MotionCheckConfig,
        metadata={"doc": "checks that every image follows the commanded motion"})

    def validate(self) -> None:
        """Cross-field checks (configtools calls this after building)."""
        if self.correct_within_mm < self.servo_tolerance_mm:
            raise ConfigError(
                f"correct_within_mm: {self.correct_within_mm} is below servo_tolerance_mm "
                f"{self.servo_tolerance_mm}")
        if self.planner.tilt_range_deg[1] > self.safety.max_tilt_deg:
            raise ConfigError(
                f"planner.tilt_range_deg: upper {self.planner.tilt_range_deg[1]} deg is above "
                f"safety.max_tilt_deg {self.safety.max_tilt_deg}")
        for i, (_, tilt) in enumerate(self.verify.orientations_deg):
            if not 0.0 <= tilt <= self.safety.max_tilt_deg:
                raise ConfigError(
                    f"verify.orientations_deg[{i}]: tilt {tilt} deg is outside 0.."
                    f"{self.safety.max_tilt_deg} (safety.max_tilt_deg)")
        if self.reestimate_after_poses and self.reestimate_after_poses > self.poses:
            raise ConfigError(
                f"reestimate_after_poses: {self.reestimate_after_poses} is above poses "
                f"{self.poses}")
        grid = self.camera_to_robot
        half_diag = (grid.points_per_axis - 1) / 2.0 * grid.step_mm * 3 ** 0.5
        if not half_diag <= self.safety.max_deviation_mm:
            raise ConfigError(
                f"camera_to_robot: the grid ({grid.points_per_axis} points x "
                f"{grid.step_mm} mm) reaches {half_diag:.3f} mm from the reference point, "
                f"beyond safety.max_deviation_mm {self.safety.max_deviation_mm}")
        if not half_diag * 2 <= self.safety.max_move.grid.mm:
            raise ConfigError(
                f"camera_to_robot: grid moves up to {2 * half_diag:.3f} mm are longer than "
                f"safety.max_move.grid.mm {self.safety.max_move.grid.mm}")
        for name in ("camera_to_robot", "repeatability"):
            tilt = getattr(self, name).tilt_deg
            if tilt > self.safety.max_tilt_deg:
                raise ConfigError(f"{name}.tilt_deg: {tilt} is above safety.max_tilt_deg "
                                  f"{self.safety.max_tilt_deg}")

    def thesis_baseline(self) -> ProcedureConfig:
        """The thesis' plain procedure (Fig. 11) with the same limits: servo every pose to
        the tolerance, no residual correction, no early re-estimate."""
        from dataclasses import replace

        return replace(self, correct_within_mm=self.servo_tolerance_mm,
                       residual_correction=False, reestimate_after_poses=0,
                       update_before_reestimate=False)


DEFAULT_PROCEDURE_CONFIG = ProcedureConfig()
