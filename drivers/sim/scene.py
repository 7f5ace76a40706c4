"""The scene file of the simulated cell: what the cell *really* is (docs/scene.md).

A scene is YAML read into the frozen dataclasses below with
:func:`pivotd.configtools.from_mapping`, so unknown keys, wrong types and out-of-range values
are errors naming the key path, e.g. ``tool.tip_radius_mm: 9.0 mm is above the maximum 5.0 mm``.

Sections (every key optional; the defaults are a realistic, perfect-enough cell):

* ``seed``: seeds every random draw (robot repeatability, image noise, dust), so a run is
  reproducible; ``time_scale``: simulated seconds per wall-clock second (motion runs faster).
* ``reference_mm``: where the two camera views cross, robot base frame (mm).
* ``robot``: the simulated controller's :class:`pivotd.drivers.sim.controller.ControllerSettings`
  (limits, motion times, repeatability, resolution, ``faults``) plus ``geometry``: small
  kinematic offsets of the true robot that the daemon does not know, plus the error its
  encoders do not see (:class:`pivotd.drivers.sim.unobserved.UnobservedRobotError`:
  ``unobserved_repeatability_mm/_deg``, ``backlash_mm/_deg``, ``thermal_drift_*``).
* ``tool``: the mounted tool (its true TCP is ``tool.true_tcp_mm``, flange -> pivot, mm);
  or ``tools`` (a library of named tools) with ``mounted: <name>``.
* ``cameras``: ``x`` and ``y`` (the renderer's CameraModel: PPMM, size, misalignment) and
  their ``imaging`` conditions (blur, noise, vignetting, dust, a second large object);
  ``cameras.imaging`` is common to both, ``cameras.<view>.imaging`` overrides it key by key.
* ``camera_faults``: a list of faults the simulated cameras produce on demand.
* ``obstacles``: the cameras, backlights and fixtures as solid boxes and the tip's physical
  keep-in (base frame, mm), judged by the safety oracle (drivers/sim/oracle.py).

The daemon never reads a scene: its config holds only nominal values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pivotd.configtools import from_mapping, load_yaml
from pivotd.drivers.sim.controller import ControllerSettings
from pivotd.drivers.sim.oracle import ObstaclesSection
from pivotd.drivers.sim.render import CameraModel, ImagingConditions, ToolShape
from pivotd.drivers.sim.unobserved import UnobservedRobotError
from pivotd.errors import ConfigError
from pivotd.joints import AXIS_NAMES
from pivotd.kinematics import FixedOffset, RobotGeometry
from pivotd.resources import default_scene_path

#: Views of the two cameras; image x follows robot +z in both.
VIEWS: tuple[str, str] = ("x", "y")


def _f(default: Any, doc: str, **meta: Any) -> Any:
    """A dataclass field with its one-line doc and inclusive bounds (min/max) or choices."""
    meta["doc"] = doc
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


# --- robot: kinematic offsets unknown to the daemon ------------------------------------------
@dataclass(frozen=True)
class OffsetSection:
    """A small fixed rigid offset in the kinematic chain (translation then rotation)."""

    translation_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "translation of the offset (mm)", min=-5.0, max=5.0)
    rotation_deg: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "rotation (rx, ry, rz) of the offset, Rz @ Ry @ Rx (deg)",
        min=-1.0, max=1.0)

    def offset(self) -> FixedOffset:
        return FixedOffset(tuple(self.translation_mm), tuple(self.rotation_deg))


_IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
#: largest deviation of a linear_axes entry from the identity (1 %: 10 um per mm, ~0.57 deg)
MAX_LINEAR_AXES_DEVIATION = 0.01


@dataclass(frozen=True)
class GeometrySection:
    """The true robot's kinematic chain (pivotd.kinematics.RobotGeometry), as small offsets
    from the ideal robot. The daemon assumes the ideal robot; these make the cell differ."""

    linear_axes: tuple[tuple[float, float, float], ...] = _f(
        _IDENTITY3, "3x3: column k is the base displacement of a 1 mm move of axis k (mm/mm); "
        "each entry within 0.01 of the identity")
    after_linear: OffsetSection = _f(OffsetSection(), "offset after the linear stage")
    after_azimuth: OffsetSection = _f(OffsetSection(), "offset after the azimuth joint")
    after_tilt: OffsetSection = _f(OffsetSection(), "offset after the tilt joint (to the flange)")
    azimuth_zero_deg: float = _f(0.0, "azimuth zero offset (deg)", min=-1.0, max=1.0)
    tilt_zero_deg: float = _f(0.0, "tilt zero offset (deg)", min=-1.0, max=1.0)

    def validate(self) -> None:
        if len(self.linear_axes) != 3:
            raise ConfigError(f"linear_axes: expected 3 rows, got {len(self.linear_axes)}")
        for i, row in enumerate(self.linear_axes):
            for j, value in enumerate(row):
                deviation = abs(value - _IDENTITY3[i][j])
                if deviation > MAX_LINEAR_AXES_DEVIATION:
                    raise ConfigError(
                        f"linear_axes[{i}][{j}]: {value} is {deviation:.4g} off the identity "
                        f"(at most {MAX_LINEAR_AXES_DEVIATION})")

    def geometry(self) -> RobotGeometry:
        """The true robot's RobotGeometry."""
        return RobotGeometry(
            linear_axes=tuple(tuple(float(v) for v in row) for row in self.linear_axes),
            after_linear=self.after_linear.offset(),
            after_azimuth=self.after_azimuth.offset(),
            after_tilt=self.after_tilt.offset(),
            azimuth_zero_deg=self.azimuth_zero_deg,
            tilt_zero_deg=self.tilt_zero_deg,
        )

    @property
    def is_ideal(self) -> bool:
        return self.geometry() == RobotGeometry()


def _robot_section_class() -> type:
    """``robot:``: the controller's ControllerSettings with ``geometry`` range-checked.

    Built by subclassing so every ControllerSettings key (and its range metadata) is a key of
    ``robot`` with the same key path (``robot.faults...``). ``geometry`` (the true kinematic
    chain) is redeclared as a :class:`GeometrySection` so the offsets must stay small; its keys
    are those of :class:`pivotd.kinematics.RobotGeometry`.
    """
    params = getattr(ControllerSettings, "__dataclass_params__", None)
    frozen = bool(getattr(params, "frozen", True))

    @dataclass(frozen=frozen)
    class RobotSection(ControllerSettings, UnobservedRobotError):  # type: ignore[misc, valid-type]
        geometry: GeometrySection = _f(  # type: ignore[assignment]
            GeometrySection(), "small kinematic offsets of the true robot (unknown to pivotd)")

        def validate(self) -> None:
            ControllerSettings.validate(self)
            UnobservedRobotError.validate(self)

        def controller_settings(self) -> ControllerSettings:
            """The ControllerSettings, with ``geometry`` as a RobotGeometry."""
            names = [f.name for f in dataclasses.fields(ControllerSettings) if f.init]
            values = {n: getattr(self, n) for n in names}
            values["geometry"] = self.geometry.geometry()
            return ControllerSettings(**values)

    RobotSection.__doc__ = (
        "robot: the simulated controller (ControllerSettings) and the true kinematic offsets.")
    RobotSection.__module__ = __name__
    RobotSection.__qualname__ = "RobotSection"
    return RobotSection


RobotSection = _robot_section_class()


# --- tools ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ToolSection:
    """One physical tool: its true TCP and the shape the cameras see (pivotd.drivers.sim.render)."""

    name: str = _f("stylus", "a label for logs and reports")
    tool_id: int = _f(1, "the daemon's tool number this tool is (config tools.<id>)",
                      min=1, max=255)
    true_tcp_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, -120.0), "true TCP, flange -> pivot (tip sphere centre), flange frame (mm)",
        min=-500.0, max=500.0)
    tip_radius_mm: float = _f(0.5, "radius of the spherical tip (mm)", min=0.05, max=5.0)
    body: Literal["stylus", "cone", "cylinder", "needle", "pencil"] = _f(
        "stylus", "body shape: stylus (ball on a thin stem), cone, cylinder, needle, pencil "
        "(a shallow cone tangent to the ball)")
    body_radius_mm: float | None = _f(
        None, "radius of the shaft (mm); null: the shape's default (stylus 0.25, cone 1.5, "
        "needle 0.6, pencil 1.3; a cylinder uses the tip radius)", min=0.01, max=20.0)
    cone_half_angle_deg: float | None = _f(
        None, "half angle of a cone, needle or pencil (deg); null: 20 (cone), 6 (needle), "
        "10 (pencil)", min=1.0, max=59.0)
    wear_flat_mm: float = _f(0.0, "depth of a wear flat on the tip along the axis (mm)",
                             min=0.0, max=1.0)
    asymmetry: float = _f(0.0, "relative out-of-roundness of the tip, r (1 + a cos 2 phi)",
                          min=-0.19, max=0.19)
    # the orientation of the out-of-roundness (the tool-shape keys of the scene)
    asymmetry_angle_deg: float = _f(
        0.0, "orientation of the out-of-roundness from the projected axis (deg): "
        "r (1 + a cos 2 (phi - angle))", min=-180.0, max=180.0)

    stem_angle_deg: float = _f(
        0.0, "the body's axis off the flange axis (deg): a bent stem or a crooked mounting",
        min=0.0, max=10.0)
    stem_angle_azimuth_deg: float = _f(
        0.0, "direction of the stem angle about the flange z axis, from flange x (deg)",
        min=-360.0, max=360.0)
    ball_offset_mm: float = _f(
        0.0, "the ball centre's offset from the body's axis (mm): an eccentric ball",
        min=0.0, max=1.0)
    ball_offset_azimuth_deg: float = _f(
        0.0, "direction of the ball offset about the flange z axis, from flange x (deg)",
        min=-360.0, max=360.0)

    def validate(self) -> None:
        if self.ball_offset_mm >= self.tip_radius_mm:
            raise ConfigError(
                f"ball_offset_mm: {self.ball_offset_mm} must be below tip_radius_mm "
                f"{self.tip_radius_mm}")
        if self.wear_flat_mm >= self.tip_radius_mm:
            raise ConfigError(
                f"wear_flat_mm: {self.wear_flat_mm} must be below tip_radius_mm "
                f"{self.tip_radius_mm}")

    def shape(self) -> ToolShape:
        """The renderer's ToolShape of this tool."""
        return ToolShape(
            tip_radius_mm=self.tip_radius_mm, body=self.body, body_radius_mm=self.body_radius_mm,
            cone_half_angle_deg=self.cone_half_angle_deg, wear_flat_mm=self.wear_flat_mm,
            asymmetry=self.asymmetry, asymmetry_angle_deg=self.asymmetry_angle_deg,
            stem_angle_deg=self.stem_angle_deg, stem_angle_azimuth_deg=self.stem_angle_azimuth_deg,
            ball_offset_mm=self.ball_offset_mm,
            ball_offset_azimuth_deg=self.ball_offset_azimuth_deg)


# --- cameras ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImagingSection:
    """Illumination, optics and sensor of one camera (the renderer's ImagingConditions).

    Grey levels are 8-bit DN.
    """

    blur_sigma_px: float = _f(1.2, "Gaussian PSF sigma (px)", min=0.0, max=20.0)
    noise_sigma_grey: float = _f(2.0, "total noise std at the background level (DN)",
                                 min=0.0, max=50.0)
    read_noise_grey: float = _f(1.0, "signal-independent part of the noise (DN)",
                                min=0.0, max=50.0)
    vignetting: float = _f(0.06, "relative brightness fall-off in the corners", min=0.0, max=0.9)
    background_grey: float = _f(225.0, "backlight level (DN)", min=1.0, max=255.0)
    tool_grey: float = _f(20.0, "level of the tool's silhouette (DN)", min=0.0, max=254.0)
    dust_count: int = _f(30, "fixed dust blobs on the optics", min=0, max=10000)
    dust_sigma_px: tuple[float, float] = _f((1.5, 4.0), "range of the dust blob sigmas (px)",
                                            min=0.1, max=100.0)
    dust_depth: float = _f(0.35, "largest peak attenuation of a dust blob", min=0.0, max=1.0)
    dust_seed: int | None = _f(None, "seed of the dust pattern; null: from seed and the view",
                               min=0, max=2**31 - 1)
    second_object: bool = _f(False, "a large dark fixture in the lower left of the frame")
    halo_amplitude: float = _f(
        0.0, "bright fringe just outside the silhouette (diffraction, scatter): peak relative "
        "brightening at the edge; 0: none", min=0.0, max=2.0)
    halo_width_px: float = _f(1.5, "decay length of the fringe (px)", min=0.1, max=20.0)
    backlight_gradient: float = _f(
        0.0, "relative linear fall-off of the backlight across the frame (0.15: +-15 %)",
        min=0.0, max=0.9)
    backlight_gradient_deg: float = _f(
        0.0, "direction in which the backlight brightens (image deg from +x towards +y)",
        min=-360.0, max=360.0)

    def validate(self) -> None:
        if self.tool_grey >= self.background_grey:
            raise ConfigError(
                f"tool_grey: {self.tool_grey} must be below background_grey "
                f"{self.background_grey} (a backlit silhouette)")
        if self.dust_sigma_px[0] > self.dust_sigma_px[1]:
            raise ConfigError(
                f"dust_sigma_px: lower {self.dust_sigma_px[0]} must be <= upper "
                f"{self.dust_sigma_px[1]}")

    def conditions(self, dust_seed: int) -> ImagingConditions:
        """The renderer's ImagingConditions; ``dust_seed`` applies when dust_seed is null."""
        return ImagingConditions(
            blur_sigma_px=self.blur_sigma_px, noise_sigma_grey=self.noise_sigma_grey,
            read_noise_grey=self.read_noise_grey, vignetting=self.vignetting,
            background_grey=self.background_grey, tool_grey=self.tool_grey,
            dust_count=self.dust_count, dust_sigma_px=tuple(self.dust_sigma_px),
            dust_depth=self.dust_depth,
            dust_seed=self.dust_seed if self.dust_seed is not None else dust_seed,
            second_object=self.second_object, halo_amplitude=self.halo_amplitude,
            halo_width_px=self.halo_width_px, backlight_gradient=self.backlight_gradient,
            backlight_gradient_deg=self.backlight_gradient_deg)


@dataclass(frozen=True)
class CameraSection:
    """One telecentric camera (the renderer's CameraModel without view and reference)."""

    width_px: int = _f(2448, "image width (px)", min=16, max=16384)
    height_px: int = _f(2048, "image height (px)", min=16, max=16384)
    ppmm: float = _f(359.774, "true scale (px per mm)", min=1.0, max=10000.0)
    misalignment_deg: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "rotation of the camera about base x, y, z off the nominal axes (deg)",
        min=-5.0, max=5.0)
    image_y_sign: int = _f(1, "+1 if image y increases with the robot axis, -1 otherwise",
                           choices=(1, -1))
    exposure_us: float = _f(2000.0, "exposure reported with each frame (us)", min=1.0, max=1e7)
    transfer_s: float = _f(0.04, "latency from the trigger to the frame delivered: exposure "
                           "and readout (simulated s)", min=0.0, max=60.0)
    imaging: ImagingSection = _f(ImagingSection(), "imaging conditions of this camera "
                                 "(cameras.imaging, overridden key by key)")

    def model(self, view: str, reference_mm: tuple[float, float, float]) -> CameraModel:
        """The renderer's CameraModel of this camera."""
        return CameraModel(
            view=view, width_px=self.width_px, height_px=self.height_px, ppmm=self.ppmm,
            reference_mm=tuple(reference_mm), misalignment_deg=tuple(self.misalignment_deg),
            image_y_sign=self.image_y_sign)


@dataclass(frozen=True)
class CamerasSection:
    """The two cameras: ``imaging`` common to both, then ``x`` and ``y``."""

    imaging: ImagingSection = _f(ImagingSection(), "imaging conditions common to both cameras")
    x: CameraSection = _f(CameraSection(), "the x camera: image y follows robot x")
    y: CameraSection = _f(CameraSection(), "the y camera: image y follows robot y")

    def camera(self, view: str) -> CameraSection:
        if view not in VIEWS:
            raise ValueError(f"camera view must be 'x' or 'y', got {view!r}")
        return self.x if view == "x" else self.y


# --- camera faults ----------------------------------------------------------------------------
CameraFaultKind = Literal[
    "timeout", "slow", "disconnect", "blank", "saturated", "half_exposed", "out_of_view",
    "second_object", "second_tool", "dust_on_tip", "repeat_previous", "frozen",
]
#: faults that change the image (the others change whether or when a frame arrives)
IMAGE_FAULTS: frozenset[str] = frozenset(
    {"blank", "saturated", "half_exposed", "out_of_view", "second_object", "second_tool",
     "dust_on_tip"})
#: faults that deliver an image of another moment under a fresh frame counter and timestamp
#: (nothing in the frame's metadata shows it; only the image content can):
#: repeat_previous - the image of the previous pose the robot rested at (a queued buffer, a
#: trigger before the axes moved: the frame from before the move); frozen - the image stops
#: changing (the last frame delivered before the fault, again and again)
STALE_FAULTS: frozenset[str] = frozenset({"repeat_previous", "frozen"})


@dataclass(frozen=True)
class CameraFault:
    """A camera fault on demand.

    When: on the camera's grabs number ``from_grab`` .. ``from_grab + grabs - 1`` (1-based,
    counted per camera from the cell's start); ``grabs: 0`` means every grab from
    ``from_grab`` on. So: always = the defaults; the Nth grab = ``from_grab: N, grabs: 1``;
    for the first N grabs = ``grabs: N``.

    Kinds: timeout (no frame: the grab raises CameraTimeout after its timeout), slow (the
    frame arrives after ``delay_s``; CameraTimeout if that exceeds the grab's timeout),
    disconnect (CameraConnectionLost), blank (a black frame: no light), saturated (a grossly
    over-exposed frame), half_exposed (the lower half of the frame black), out_of_view (the
    tool is not in the frame), second_object (a large dark fixture), second_tool (a second
    tool-like silhouette at ``offset_mm`` from the tip), dust_on_tip (a particle of radius
    ``size_mm`` stuck on the tip's outline at ``angle_deg``), repeat_previous (the image of
    the previous pose the robot rested at, under a fresh frame counter and timestamp: the
    stale frame from before the move), frozen (the image stops changing: the last frame
    delivered before the fault, under fresh counters). repeat_previous and frozen apply to
    the ``sim`` camera and to the emulator feeder of ``pivotd sim-cell --frames-dir``.
    """

    kind: CameraFaultKind = field(metadata={"doc": "what goes wrong (see the class docstring)"})
    camera: Literal["x", "y", "both"] = _f("both", "which camera: x, y or both")
    from_grab: int = _f(1, "first affected grab, 1-based", min=1, max=10**9)
    grabs: int = _f(0, "number of affected grabs; 0: every grab from from_grab on",
                    min=0, max=10**9)
    delay_s: float = _f(5.0, "slow: delay before the frame arrives (simulated s)",
                        min=0.0, max=3600.0)
    size_mm: float = _f(0.04, "dust_on_tip: radius of the particle (mm)", min=0.001, max=2.0)
    angle_deg: float = _f(
        20.0, "dust_on_tip: where on the tip's outline, from the image -x direction (the "
        "bottom point) towards image +y (deg)", min=-180.0, max=180.0)
    offset_mm: tuple[float, float] = _f(
        (0.8, 1.6), "second_tool: offset of the second tip along image x and image y (mm)",
        min=-50.0, max=50.0)

    def applies(self, view: str, grab_number: int) -> bool:
        """True if this fault affects grab ``grab_number`` (1-based) of camera ``view``."""
        if self.camera not in ("both", view):
            return False
        if grab_number < self.from_grab:
            return False
        return self.grabs == 0 or grab_number < self.from_grab + self.grabs


# --- the scene --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    """The whole simulated cell (see the module docstring and docs/scene.md)."""

    seed: int = _f(1, "seeds every random draw of the cell", min=0, max=2**31 - 1)
    time_scale: float = _f(1.0, "simulated seconds per wall-clock second", min=0.01, max=10000.0)
    reference_mm: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "where the two camera views cross (image centres), base frame (mm)",
        min=-1000.0, max=1000.0)
    robot: RobotSection = _f(RobotSection(), "the simulated robot controller")  # type: ignore
    tool: ToolSection = _f(ToolSection(), "the mounted tool")
    tools: dict[str, ToolSection] = _f({}, "a library of named tools (see mounted)")
    mounted: str | None = _f(None, "the mounted tool by name in tools (instead of tool)")
    cameras: CamerasSection = _f(CamerasSection(), "the x and y cameras")
    camera_faults: tuple[CameraFault, ...] = _f((), "camera faults on demand")
    # the cell's solid obstacles and physical keep-in, for the safety oracle
    obstacles: ObstaclesSection = _f(ObstaclesSection(), "cameras, backlights, fixtures "
                                     "(base frame mm) and the tip's physical keep-in")

    def validate(self) -> None:
        if self.mounted is not None and self.mounted not in self.tools:
            known = ", ".join(sorted(self.tools)) or "none"
            raise ConfigError(f"mounted: {self.mounted!r} is not in tools (known: {known})")

    def camera_model(self, view: str) -> CameraModel:
        """The true CameraModel of camera ``view`` ("x" or "y")."""
        return self.cameras.camera(view).model(view, self.reference_mm)

    def imaging_conditions(self, view: str) -> ImagingConditions:
        """The ImagingConditions of camera ``view``; the dust differs between the views."""
        dust_seed = (self.seed * 7919 + VIEWS.index(view) * 104729 + 7) % (2**31 - 1)
        return self.cameras.camera(view).imaging.conditions(dust_seed)


def _merge_imaging(data: Mapping[str, Any]) -> dict[str, Any]:
    """Resolve ``cameras.imaging`` (common) into ``cameras.<view>.imaging`` key by key.

    Each part is validated on its own first, so an error names the key where it was written.
    """
    out = dict(data)
    cameras = data.get("cameras")
    if not isinstance(cameras, Mapping):
        return out  # from_mapping reports a wrong type with its path
    cameras = dict(cameras)
    common = cameras.get("imaging") or {}
    from_mapping(ImagingSection, common, "cameras.imaging")
    for view in VIEWS:
        cam = cameras.get(view)
        if cam is None:
            cam = {}
        if not isinstance(cam, Mapping):
            continue
        cam = dict(cam)
        own = cam.get("imaging") or {}
        if not isinstance(own, Mapping):
            continue
        if not isinstance(common, Mapping):
            continue
        from_mapping(ImagingSection, own, f"cameras.{view}.imaging")
        cam["imaging"] = {**common, **own}
        cameras[view] = cam
    out["cameras"] = cameras
    return out


def _check_full_limits(data: Mapping[str, Any]) -> None:
    """robot.limits.lower / upper must name all five axes: a missing axis would silently
    default to 0 (a Joints default), which is never what a scene author means."""
    robot = data.get("robot")
    limits = robot.get("limits") if isinstance(robot, Mapping) else None
    if not isinstance(limits, Mapping):
        return
    for side in ("lower", "upper"):
        axes = limits.get(side)
        if isinstance(axes, Mapping):
            missing = [a for a in AXIS_NAMES if a not in axes]
            if missing:
                raise ConfigError(
                    f"robot.limits.{side}: give all five axes ({', '.join(AXIS_NAMES)}); "
                    f"missing: {', '.join(missing)}")


def scene_from_mapping(data: Any) -> Scene:
    """Build a Scene from a parsed YAML mapping (None: the default scene)."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"(top level): expected a mapping, got {type(data).__name__}")
    if "mounted" in data and data.get("mounted") is not None and "tool" in data:
        raise ConfigError("mounted: give either tool (the mounted tool itself) or mounted "
                          "(a name in tools), not both")
    data = _merge_imaging(data)
    _check_full_limits(data)
    tools = data.get("tools")
    if isinstance(tools, Mapping):
        # a library tool is named by its key unless it says otherwise
        data["tools"] = {
            key: ({"name": str(key), **tool} if isinstance(tool, Mapping) and "name" not in tool
                  else tool)
            for key, tool in tools.items()}
    scene = from_mapping(Scene, data)
    if scene.mounted is not None:
        scene = dataclasses.replace(scene, tool=scene.tools[scene.mounted])
    return scene


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; errors are ConfigError("<file>: <key path>: <reason>")."""
    data = load_yaml(path)
    try:
        return scene_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


# The shipped default scene (config/scenes/default.yaml in the repo, package data in the wheel).
DEFAULT_SCENE_PATH = default_scene_path()
