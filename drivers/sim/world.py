"""The simulated test cell in one process: robot controller, tool, two cameras, faults.

:class:`SimCell` holds the scene (drivers/sim/scene.py), one :class:`SimClock`, the simulated
controller and the two cameras' models. What the cameras see is always the tool at the robot's
TRUE pose: the controller's ``true_joints`` (repeatability noise and command rounding
included) plus the error its encoders do not see (``flange_joints``, unobserved.py), through
the TRUE kinematic chain (``robot.geometry``) with the TRUE TCP
(``tool.true_tcp_mm``), never the reported joints or the nominal values the daemon holds.

Frames are rendered by :func:`pivotd.drivers.sim.render.render_view`. Rendering a 2448x2048
frame costs ~0.1 s without noise and as much again for the noise, so the cell renders each view
noise-free once per (pose, fault) and caches it with its per-pixel noise sigma; each frame then
only adds fresh noise (same model as the renderer: read noise plus shot noise proportional to
the signal). At rest (a repeatability run, the reference pair) a grab costs the noise only.

Camera faults (scene ``camera_faults``) are counted per camera: every frame a camera delivers
(a grab of the ``sim`` camera driver, or a frame of the emulator feeder) is one grab.

Simulated time stands still while a camera's frame is being rendered (:class:`PausableTime`,
when the cell builds its own clock): rendering costs wall-clock time a real camera does not
take, and with ``time_scale`` 50 a 0.3 s render would otherwise be 15 simulated seconds of
cycle time. A real camera's latency is modelled instead by ``cameras.<view>.transfer_s``
(simulated, waited by the ``sim`` camera driver). The emulator feeder does not pause the clock
(it renders all the time; nobody waits for its frames).

Coordinates: base frame mm; images px, x right, y down, origin at the centre of the top-left
pixel; image x follows robot +z.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pivotd.drivers.sim.clock import SimClock
from pivotd.drivers.sim.controller import SimRobotController
from pivotd.drivers.sim.oracle import SafetyOracle
from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    RenderedView,
    ViewTruth,
    render_view,
)
from pivotd.drivers.sim.render_worker import RenderWorkers
from pivotd.drivers.sim.scene import (
    IMAGE_FAULTS,
    STALE_FAULTS,
    VIEWS,
    CameraFault,
    Scene,
    load_scene,
)
from pivotd.drivers.sim.stale import StaleFrames
from pivotd.drivers.sim.unobserved import UnobservedErrorModel, UnobservedRobotError
from pivotd.joints import Joints
from pivotd.kinematics import forward
from pivotd.threads import background_executor

# cached noise-free renders per view: the plain pose plus a few fault variants
_CACHE_SIZE = 4
# how much a saturated frame is over-exposed (background and tool clip at 255)
_SATURATION_GAIN = 16.0
# mean level of an unexposed (blank) frame, DN (a dark frame, not exactly 0)
_DARK_LEVEL_GREY = 3.0


class PausableTime:
    """A monotonic time source (s) that stands still while :meth:`paused` is active.

    Pauses may overlap (both cameras render at once): time stands still from the first pause
    starting until the last one ends, and that interval is excluded for ever after.
    """

    def __init__(self, source: Callable[[], float] = time.monotonic) -> None:
        self._source = source
        self._lock = threading.Lock()
        self._active = 0
        self._paused_at = 0.0
        self._excluded = 0.0

    def __call__(self) -> float:
        with self._lock:
            if self._active:
                return self._paused_at - self._excluded
            return self._source() - self._excluded

    @property
    def excluded_s(self) -> float:
        """Wall-clock seconds spent paused so far (ended pauses only)."""
        with self._lock:
            return self._excluded

    @contextmanager
    def paused(self) -> Iterator[None]:
        with self._lock:
            if self._active == 0:
                self._paused_at = self._source()
            self._active += 1
        try:
            yield
        finally:
            with self._lock:
                self._active -= 1
                if self._active == 0:
                    self._excluded += self._source() - self._paused_at


@dataclasses.dataclass(frozen=True)
class CellFrame:
    """One frame of a simulated camera: the image, its truth (None when the tool is not in
    view), the simulated time of the exposure (s), the 1-based grab number of this camera and
    the names of the image faults applied."""

    image: np.ndarray
    truth: ViewTruth | None
    time_s: float
    grab_number: int
    faults: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class _Clean:
    """A cached noise-free render: the image (float32, + 0.5 for rounding) and noise sigma."""

    image_plus_half: np.ndarray
    sigma: np.ndarray | None
    truth: ViewTruth | None


class SimCell:
    """The whole simulated cell (see the module docstring).

    Public attributes: ``scene``, ``clock`` (SimClock), ``controller`` (SimRobotController),
    ``geometry`` (the TRUE RobotGeometry), ``tool`` (the mounted ToolSection), ``tool_shape``,
    ``camera_models`` ({"x": CameraModel, "y": CameraModel}), ``imaging``
    ({"x": ImagingConditions, ...}), ``camera_faults`` (the armed CameraFault list).
    """

    def __init__(self, scene: Scene, clock: SimClock | None = None,
                 source: Path | None = None) -> None:
        self.scene = scene
        self.source = source
        # without a clock of the caller's, simulated time stands still while frames render
        self.time_source: PausableTime | None = None
        if clock is None:
            self.time_source = PausableTime()
            clock = SimClock(scene.time_scale, monotonic=self.time_source)
        self.clock = clock
        seeds = np.random.SeedSequence(scene.seed).spawn(1 + len(VIEWS))
        robot_seed = int(seeds[0].generate_state(1)[0])
        self.geometry = scene.robot.geometry.geometry()
        self.controller = SimRobotController(
            scene.robot.controller_settings(), self.clock, seed=robot_seed)
        # the robot's error its encoders do not see (drivers/sim/unobserved.py)
        self.unobserved = UnobservedErrorModel(
            UnobservedRobotError.from_section(scene.robot), self.geometry, self.clock.now,
            np.random.SeedSequence(scene.seed).spawn(2 + len(VIEWS))[-1])
        self.controller.move_observers.append(self.unobserved.on_move)
        self.tool = scene.tool
        self.tool_shape = scene.tool.shape()
        self.camera_models: dict[str, CameraModel] = {v: scene.camera_model(v) for v in VIEWS}
        self.imaging: dict[str, ImagingConditions] = {
            v: scene.imaging_conditions(v) for v in VIEWS}
        self._noise_rng = {v: np.random.default_rng(seeds[1 + i]) for i, v in enumerate(VIEWS)}
        self._locks = {v: threading.Lock() for v in VIEWS}
        self._cache: dict[str, OrderedDict[tuple[Any, ...], _Clean]] = {
            v: OrderedDict() for v in VIEWS}
        self._backgrounds: dict[tuple[Any, ...], np.ndarray] = {}
        self._count_lock = threading.Lock()
        self._grabs = {v: 0 for v in VIEWS}
        self._fault_base = {v: 0 for v in VIEWS}
        self.camera_faults: tuple[CameraFault, ...] = tuple(scene.camera_faults)
        # repeat_previous / frozen: what each camera delivered (drivers/sim/stale.py)
        self.stale_frames = StaleFrames()
        self._servers: list[Any] = []
        self._pool: ThreadPoolExecutor | None = None
        self._render_workers: Any = None  # RenderWorkers once started (render_worker.py)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_scene(cls, scene: Scene, clock: SimClock | None = None) -> SimCell:
        """The cell of ``scene`` (a new SimClock with the scene's time_scale by default)."""
        return cls(scene, clock)

    @classmethod
    def from_file(cls, path: str | Path, clock: SimClock | None = None) -> SimCell:
        """The cell of the scene file ``path`` (ConfigError naming the file and key path)."""
        return cls(load_scene(path), clock, source=Path(path))

    # --- truth ----------------------------------------------------------------------------
    @property
    def flange_joints(self) -> Joints:
        """Where the flange truly is, as joints: the controller's true joints plus the error
        its encoders do not see (``robot.unobserved_*``, backlash, thermal drift). What the
        cameras see; equal to ``controller.true_joints`` when those keys are 0."""
        return self.unobserved.apply(self.controller.true_joints)

    @property
    def true_tcp_mm(self) -> np.ndarray:
        """The mounted tool's true TCP, flange -> pivot, flange frame (mm, shape (3,))."""
        return np.array(self.tool.true_tcp_mm, dtype=float)

    def true_pose(self, joints: Joints | None = None) -> np.ndarray:
        """True flange pose (4x4, flange -> base, mm) at ``joints`` (default: the robot's
        true joints now) through the true geometry."""
        return forward(self.flange_joints if joints is None else joints, self.geometry)

    def true_pivot_mm(self, joints: Joints | None = None) -> np.ndarray:
        """Where the tool's pivot (tip sphere centre) truly is, base frame (mm, shape (3,))."""
        pose = self.true_pose(joints)
        return pose[:3, :3] @ self.true_tcp_mm + pose[:3, 3]

    def oracle(self) -> SafetyOracle:
        """The safety oracle of this cell: the scene's obstacles, the controller's limits,
        the true geometry and the mounted tool's true TCP (drivers/sim/oracle.py)."""
        return SafetyOracle(self.scene.obstacles, self.controller.settings.limits,
                            self.geometry, self.tool.true_tcp_mm)

    def true_axis(self, joints: Joints | None = None) -> np.ndarray:
        """True tool axis (unit, from the tip towards the flange: the flange z axis), base."""
        return self.true_pose(joints)[:3, 2].copy()

    # --- faults ---------------------------------------------------------------------------
    def set_camera_faults(self, faults: Sequence[CameraFault]) -> None:
        """Arm other camera faults at run time; their grab numbers count from now."""
        with self._count_lock:
            self.camera_faults = tuple(faults)
            self._fault_base = dict(self._grabs)

    def next_grab(self, view: str) -> tuple[int, tuple[CameraFault, ...]]:
        """Count one grab of camera ``view``; return its number (1-based, since the cell or
        the last set_camera_faults) and the faults that apply to it."""
        _check_view(view)
        with self._count_lock:
            self._grabs[view] += 1
            number = self._grabs[view] - self._fault_base[view]
            active = tuple(f for f in self.camera_faults if f.applies(view, number))
        return number, active

    def grab_counts(self) -> dict[str, int]:
        """Frames delivered so far per camera (every grab, faulty or not)."""
        with self._count_lock:
            return dict(self._grabs)

    # --- rendering ------------------------------------------------------------------------
    def render_view(self, view: str, joints: Joints | None = None,
                    faults: Sequence[CameraFault] = (), noise: bool = True) -> RenderedView:
        """What camera ``view`` sees now (or at ``joints``, true joints), with the image
        ``faults`` applied (timing faults are ignored here). The truth is the renderer's
        (pivot projection, px); for out_of_view it is still where the tip would be."""
        _check_view(view)
        if joints is None:
            joints = self.flange_joints
        frame = self.render_frame(view, faults, joints=joints, noise=noise)
        truth = frame.truth if frame.truth is not None else self._truth_only(view, joints)
        return RenderedView(image=frame.image, truth=truth)

    def render(self, view: str, faults: Sequence[CameraFault] = ()) -> np.ndarray:
        """The image (uint8, H x W) camera ``view`` sees of the tool at its true pose now."""
        return self.render_view(view, faults=faults).image

    def render_pair(self) -> dict[str, np.ndarray]:
        """Both cameras' images at the same instant (a simultaneous trigger): {"x", "y"}."""
        joints = self.flange_joints
        pool = self._executor()
        futures = {v: pool.submit(self.render_view, v, joints) for v in VIEWS}
        return {v: f.result().image for v, f in futures.items()}

    def grab(self, view: str, faults: Sequence[CameraFault] | None = None) -> CellFrame:
        """One frame of camera ``view`` as a camera delivers it: counts the grab and applies
        the armed image faults (or ``faults`` if given, without looking at the schedule)."""
        time_s = self.clock.now()
        joints = self.flange_joints
        number, active = self.next_grab(view)
        if faults is not None:
            active = tuple(faults)
        image_faults = tuple(f for f in active if f.kind in IMAGE_FAULTS)
        return self.render_frame(view, image_faults, joints=joints, grab_number=number,
                                 time_s=time_s)

    def feed_frames(self) -> dict[str, np.ndarray]:
        """FrameFeeder source: one grab of each camera at the same instant (image faults
        apply; timing faults cannot be expressed in a file and are skipped).

        Only frames of a robot at rest are fed: rendering takes real time, and a frame whose
        render began before a move ended would show the old pose while its file is newer than
        the daemon's grab request. So nothing is returned (the tick is skipped) unless the
        robot is in position and has not moved from the start of the render to its end.
        """
        before = self.controller.snapshot()
        if before.moving or not before.in_position:
            return {}
        time_s = self.clock.now()
        joints = self.flange_joints
        frames = self._render_feed(joints, time_s)
        after = self.controller.snapshot()
        if after.moving or not after.in_position or self.flange_joints != joints:
            return {}
        return frames

    def _render_feed(self, joints: Joints, time_s: float) -> dict[str, np.ndarray]:
        pool = self._executor()
        futures = {}
        stale: dict[str, set[str]] = {}
        for view in VIEWS:
            number, active = self.next_grab(view)
            image_faults = tuple(f for f in active if f.kind in IMAGE_FAULTS)
            stale[view] = {f.kind for f in active if f.kind in STALE_FAULTS}
            futures[view] = pool.submit(self.render_frame, view, image_faults, joints=joints,
                                        grab_number=number, time_s=time_s, pause_clock=False)
        return {v: self.stale_frames.deliver(v, joints, f.result(), stale[v]).image
                for v, f in futures.items()}

    def start_render_workers(self) -> None:
        """Render the sim cameras' frames in one worker process per view from now on
        (drivers/sim/render_worker.py); idempotent."""
        if self._render_workers is None:
            try:
                self._render_workers = RenderWorkers(self.scene, _init_render_process,
                                                     _render_in_process)
            except (OSError, ImportError) as exc:  # no semaphores (/dev/shm) in a sandbox
                logging.getLogger("pivotd.sim.render").warning(
                    "simulated cameras render on threads: no render processes (%s)", exc)

    @property
    def render_workers(self) -> Any:
        """The RenderWorkers, None when frames render on this process's threads."""
        return self._render_workers

    async def render_frame_async(self, view: str, faults: Sequence[CameraFault] = (), *,
                                 joints: Joints, grab_number: int = 0,
                                 time_s: float) -> CellFrame:
        """:meth:`render_frame` awaited: in the view's render process when they are started,
        else on the render threads; simulated time stands still meanwhile (own clock)."""
        image_faults = tuple(f for f in faults if f.kind in IMAGE_FAULTS)
        workers = self._render_workers
        if workers is None:
            render = functools.partial(self.render_frame, view, image_faults, joints=joints,
                                       grab_number=grab_number, time_s=time_s)
            return await asyncio.get_running_loop().run_in_executor(self._executor(), render)
        if self.time_source is not None:
            with self.time_source.paused():
                return await workers.render(view, image_faults, joints,
                                            grab_number=grab_number, time_s=time_s)
        return await workers.render(view, image_faults, joints, grab_number=grab_number,
                                    time_s=time_s)

    def render_executor(self) -> ThreadPoolExecutor:
        """The cell's render threads (below the event loop's priority)."""
        return self._executor()

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            # the renderer stands in for the cameras' own hardware: it must not take the
            # CPU from the daemon's event loop when the cell runs in the daemon's process
            self._pool = background_executor(len(VIEWS), "sim-render")
        return self._pool

    def _truth_only(self, view: str, joints: Joints) -> ViewTruth:
        from pivotd.drivers.sim.render import project_point

        camera = self.camera_models[view]
        cx, cy = project_point(camera, self.true_pivot_mm(joints))
        r = self.tool.tip_radius_mm * camera.ppmm
        return ViewTruth(centre_px=(cx, cy), bottom_px=(cx - r, cy), radius_px=r)

    def render_frame(self, view: str, faults: Sequence[CameraFault] = (), *,
                     joints: Joints | None = None, noise: bool = True, grab_number: int = 0,
                     time_s: float | None = None, pause_clock: bool = True) -> CellFrame:
        """Render one frame of camera ``view`` at ``joints`` (default: the true joints now)
        with the image ``faults`` (others are ignored); thread-safe. Does not count a grab.
        Simulated time stands still meanwhile if ``pause_clock`` (and the cell owns its clock).
        """
        _check_view(view)
        if time_s is None:
            time_s = self.clock.now()
        if joints is None:
            joints = self.flange_joints
        if pause_clock and self.time_source is not None:
            with self.time_source.paused():
                return self._render_frame(view, faults, joints, noise, grab_number, time_s)
        return self._render_frame(view, faults, joints, noise, grab_number, time_s)

    def _render_frame(self, view: str, faults: Sequence[CameraFault], joints: Joints,
                      noise: bool, grab_number: int, time_s: float) -> CellFrame:
        faults = tuple(f for f in faults if f.kind in IMAGE_FAULTS)
        clean = self._clean(view, joints, faults)
        cond = self.imaging[view]
        if noise and clean.sigma is not None:
            with self._locks[view]:
                values = self._noise_rng[view].standard_normal(
                    clean.image_plus_half.shape, dtype=np.float32)
            values *= clean.sigma
            values += clean.image_plus_half
        else:
            values = clean.image_plus_half.copy()
        kinds = {f.kind for f in faults}
        if "saturated" in kinds:
            values = (values - 0.5) * _SATURATION_GAIN + 0.5
        if "blank" in kinds or "half_exposed" in kinds:
            rows = slice(0, None) if "blank" in kinds else slice(values.shape[0] // 2, None)
            dark = values[rows]
            with self._locks[view]:
                dark[...] = self._noise_rng[view].standard_normal(dark.shape, dtype=np.float32)
            dark *= max(cond.read_noise_grey, 0.5)
            dark += _DARK_LEVEL_GREY + 0.5
        np.clip(values, 0.0, 255.0, out=values)
        image = values.astype(np.uint8)
        truth = None if ("out_of_view" in kinds or "blank" in kinds) else clean.truth
        return CellFrame(image=image, truth=truth, time_s=time_s, grab_number=grab_number,
                         faults=tuple(sorted(kinds)))

    def _clean(self, view: str, joints: Joints, faults: tuple[CameraFault, ...]) -> _Clean:
        """The noise-free render of ``view`` at ``joints`` with the scene-level image faults
        (out of view, second object or tool, dust on the tip), cached."""
        scene_faults = tuple(sorted(
            (f for f in faults if f.kind in ("out_of_view", "second_object", "second_tool",
                                             "dust_on_tip")),
            key=lambda f: (f.kind, f.size_mm, f.angle_deg, f.offset_mm)))
        key = (joints.as_array().tobytes(), tuple(
            (f.kind, f.size_mm, f.angle_deg, tuple(f.offset_mm)) for f in scene_faults))
        cache = self._cache[view]
        with self._locks[view]:
            hit = cache.get(key)
            if hit is not None:
                cache.move_to_end(key)
                return hit
        clean = self._render_clean(view, joints, scene_faults)
        with self._locks[view]:
            cache[key] = clean
            while len(cache) > _CACHE_SIZE:
                cache.popitem(last=False)
        return clean

    def _render_clean(self, view: str, joints: Joints,
                      faults: tuple[CameraFault, ...]) -> _Clean:
        camera = self.camera_models[view]
        cond = self.imaging[view]
        kinds = {f.kind for f in faults}
        if "second_object" in kinds:
            cond = dataclasses.replace(cond, second_object=True)
        pivot = self.true_pivot_mm(joints)
        pose = self.true_pose(joints)
        axis = pose[:3, 2].copy()
        frame_x = pose[:3, 0].copy()  # the tool frame's x: the shape's fault azimuths
        e_u, e_v = camera.image_axes()
        truth: ViewTruth | None
        if "out_of_view" in kinds:
            image = self._background(view, cond).copy()
            truth = None
        else:
            image, truth = self._tool_image(view, pivot, axis, cond, frame_x)
        for fault in faults:
            if fault.kind == "second_tool" and truth is not None:
                other = pivot + e_u * fault.offset_mm[0] + e_v * fault.offset_mm[1]
                second, _ = self._tool_image(view, other, axis, cond, frame_x)
                np.minimum(image, second, out=image)
            elif fault.kind == "dust_on_tip" and truth is not None:
                _stick_particle(image, truth, fault, camera.ppmm, cond)
        sigma = None
        if cond.noise_sigma_grey > 0:
            read2 = min(cond.read_noise_grey, cond.noise_sigma_grey) ** 2
            shot_gain = (cond.noise_sigma_grey ** 2 - read2) / max(cond.background_grey, 1e-6)
            sigma = np.sqrt(read2 + shot_gain * np.maximum(image, 0.0)).astype(np.float32)
        image += 0.5
        image.setflags(write=False)
        if sigma is not None:
            sigma.setflags(write=False)
        return _Clean(image_plus_half=image, sigma=sigma, truth=truth)

    def _background(self, view: str, cond: ImagingConditions) -> np.ndarray:
        """The noise-free frame without the tool (backlight, vignetting, dust), float32."""
        key = ("background", cond)
        with self._locks[view]:
            hit = self._backgrounds.get(key)
        if hit is not None:
            return hit
        camera = self.camera_models[view]
        quiet = dataclasses.replace(cond, noise_sigma_grey=0.0, read_noise_grey=0.0)
        # the tool far to the right of the frame (the shaft extends further right)
        far = np.asarray(camera.reference_mm, float) + camera.image_axes()[0] * (
            3.0 * (camera.width_px + camera.height_px) / camera.ppmm)
        image = render_view(self.tool_shape, far, (0.0, 0.0, 1.0), camera, quiet).image
        background = image.astype(np.float32)
        background.setflags(write=False)
        with self._locks[view]:
            self._backgrounds[key] = background
        return background

    def _tool_image(self, view: str, pivot: np.ndarray, axis: np.ndarray,
                    cond: ImagingConditions, frame_x: np.ndarray | None = None
                    ) -> tuple[np.ndarray, ViewTruth]:
        """Noise-free frame (float32, writable) of the tool at ``pivot`` / ``axis``, and the
        renderer's truth.

        Only the region of the frame the tool can darken is rendered (the tip and the shaft
        to the frame's edge, widened by the body radius and the blur), without vignetting and
        dust, and multiplied into the cached tool-less background: the renderer applies
        vignetting and dust multiplicatively after the blur, so this is the same image
        (within a grey level of rounding) at a fraction of the cost. A large region, or the
        frame-relative second object, falls back to rendering the whole frame.
        """
        camera = self.camera_models[view]
        quiet = dataclasses.replace(cond, noise_sigma_grey=0.0, read_noise_grey=0.0)
        roi = (None if cond.second_object
               else self._tool_region(camera, pivot, axis, cond, frame_x))
        if roi is None:
            rendered = render_view(self.tool_shape, pivot, axis, camera, quiet,
                                   frame_x=frame_x)
            return rendered.image.astype(np.float32), rendered.truth
        x0, y0, x1, y1 = roi
        e_u, e_v = camera.image_axes()
        width, height = x1 - x0, y1 - y0
        shift_u = x0 + (width - 1) / 2.0 - (camera.width_px - 1) / 2.0
        shift_v = y0 + (height - 1) / 2.0 - (camera.height_px - 1) / 2.0
        reference = (np.asarray(camera.reference_mm, float)
                     + (e_u * shift_u + e_v * shift_v) / camera.ppmm)
        window = dataclasses.replace(camera, width_px=width, height_px=height,
                                     reference_mm=tuple(float(v) for v in reference))
        flat = dataclasses.replace(quiet, vignetting=0.0, dust_count=0)
        rendered = render_view(self.tool_shape, pivot, axis, window, flat, frame_x=frame_x)
        image = self._background(view, cond).copy()
        flat_background = np.float32(np.floor(cond.background_grey + 0.5))
        image[y0:y1, x0:x1] *= rendered.image.astype(np.float32) / flat_background
        t = rendered.truth
        truth = ViewTruth(centre_px=(t.centre_px[0] + x0, t.centre_px[1] + y0),
                          bottom_px=(t.bottom_px[0] + x0, t.bottom_px[1] + y0),
                          radius_px=t.radius_px)
        return image, truth

    def _tool_region(self, camera: CameraModel, pivot: np.ndarray, axis: np.ndarray,
                     cond: ImagingConditions, frame_x: np.ndarray | None = None
                     ) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1), end exclusive, outside which the tool leaves the
        frame untouched; None when it is most of the frame (render all of it then)."""
        from pivotd.drivers.sim.render import project_point

        e_u, e_v = camera.image_axes()
        # the body runs along its own axis (a bent stem), from the ball less its offset
        stem, offset = self.tool_shape.stem_geometry(axis, frame_x)
        pivot = pivot - offset
        direction = np.array([float(stem @ e_u), float(stem @ e_v)])
        length = float(np.hypot(*direction))
        if length < 1e-6:
            return None
        direction /= length
        shape = self.tool_shape
        reach_mm = max(shape.tip_radius_mm * (1.0 + abs(shape.asymmetry)),
                       shape.resolved_body_radius_mm()) + shape.ball_offset_mm
        # body radius, blur tails and the renderer's 8 px tiles, with room to spare
        half = camera.ppmm * reach_mm + 4.0 * cond.blur_sigma_px + 24.0
        cx, cy = project_point(camera, pivot)
        w, h = camera.width_px, camera.height_px
        far = 2.0 * (w + h) + abs(cx) + abs(cy)
        ex, ey = cx + far * direction[0], cy + far * direction[1]
        x0 = max(int(np.floor(min(cx, ex) - half)), 0)
        x1 = min(int(np.ceil(max(cx, ex) + half)) + 1, w)
        y0 = max(int(np.floor(min(cy, ey) - half)), 0)
        y1 = min(int(np.ceil(max(cy, ey) + half)) + 1, h)
        if x1 - x0 < 16:  # (nearly) outside the frame: a small window at the nearest edge
            x0 = max(min(x0, w - 16), 0)
            x1 = min(x0 + 16, w)
        if y1 - y0 < 16:
            y0 = max(min(y0, h - 16), 0)
            y1 = min(y0 + 16, h)
        if (x1 - x0) * (y1 - y0) > 0.6 * w * h:
            return None
        return x0, y0, x1, y1

    # --- robot servers --------------------------------------------------------------------
    async def start_robot_server(self, kind: str = "tcp", **options: Any) -> Any:
        """Serve this cell's controller over Modbus (drivers/sim/robot_server.py).

        ``kind``: "tcp" (options: host, port; port 0 = a free port) or "rtu" (options: port
        = the serial device, baudrate, ...). Returns the server object; :meth:`stop` stops
        every server started here.
        """
        from pivotd.drivers.sim import robot_server

        if kind == "tcp":
            server = await robot_server.start_tcp(self.controller, **options)
        elif kind == "rtu":
            server = await robot_server.start_rtu(self.controller, **options)
        else:
            raise ValueError(f"robot server kind must be 'tcp' or 'rtu', got {kind!r}")
        self._servers.append(server)
        return server

    async def start_robot_tcp(self, host: str = "127.0.0.1", port: int = 0,
                              **options: Any) -> Any:
        """Serve the controller over Modbus TCP on ``host``:``port`` (0: a free port)."""
        return await self.start_robot_server("tcp", host=host, port=port, **options)

    async def start_robot_rtu(self, device: str, **options: Any) -> Any:
        """Serve the controller over Modbus RTU on the serial device ``device``."""
        return await self.start_robot_server("rtu", port=device, **options)

    async def stop(self) -> None:
        """Stop the robot servers started by this cell and the render threads; idempotent."""
        servers, self._servers = self._servers, []
        for server in servers:
            await _stop_server(server)
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        workers, self._render_workers = self._render_workers, None
        if workers is not None:
            workers.stop()

    def __repr__(self) -> str:
        where = f" from {self.source}" if self.source else ""
        return (f"SimCell(tool {self.tool.name!r} true TCP {tuple(self.tool.true_tcp_mm)} mm, "
                f"{self.controller!r}{where})")


async def _stop_server(server: Any) -> None:
    for name in ("stop", "close", "shutdown"):
        fn = getattr(server, name, None)
        if callable(fn):
            result = fn()
            if hasattr(result, "__await__"):
                await result
            return


#: the render process's own cell (of the same scene), built by _init_render_process
_PROCESS_CELL: SimCell | None = None


def _init_render_process(scene: Scene) -> None:
    """Build a render process's cell; its clock is never read: every frame brings its time."""
    global _PROCESS_CELL
    _PROCESS_CELL = SimCell(scene, clock=SimClock(scene.time_scale))


def _render_in_process(view: str, faults: tuple[Any, ...], joints: Joints, noise: bool,
                       grab_number: int, time_s: float) -> CellFrame:
    """One frame rendered by the render process's cell (RenderWorkers.render)."""
    assert _PROCESS_CELL is not None, "render process used before its initializer ran"
    return _PROCESS_CELL._render_frame(view, faults, joints, noise, grab_number, time_s)


def _check_view(view: str) -> None:
    if view not in VIEWS:
        raise ValueError(f"camera view must be 'x' or 'y', got {view!r}")


def _stick_particle(image: np.ndarray, truth: ViewTruth, fault: CameraFault, ppmm: float,
                    cond: ImagingConditions) -> None:
    """Draw a dark particle of radius fault.size_mm centred on the tip's outline, in place.

    The particle is an anti-aliased disc blurred with the camera's PSF and blended towards the
    tool's grey level; its angle is measured from image -x (the bottom point) towards +y.
    """
    cx, cy = truth.centre_px
    theta = np.radians(fault.angle_deg)
    px = cx - truth.radius_px * np.cos(theta)
    py = cy + truth.radius_px * np.sin(theta)
    radius = fault.size_mm * ppmm
    half = int(np.ceil(radius + 4.0 * cond.blur_sigma_px + 3.0))
    height, width = image.shape
    x0, x1 = max(int(px) - half, 0), min(int(px) + half + 1, width)
    y0, y1 = max(int(py) - half, 0), min(int(py) + half + 1, height)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    dist = np.hypot(xx - px, yy - py)
    cover = np.clip(radius - dist + 0.5, 0.0, 1.0).astype(np.float32)
    if cond.blur_sigma_px > 0:
        cover = cv2.GaussianBlur(cover, (0, 0), cond.blur_sigma_px)
    patch = image[y0:y1, x0:x1]
    blended = patch * (1.0 - cover) + float(cond.tool_grey) * cover
    np.minimum(patch, blended, out=patch)
