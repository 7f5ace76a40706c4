"""The sim camera driver: Camera protocol basics and every camera fault firing when asked."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_support import small_scene

from pivotd.drivers.sim.camera import SimCamera
from pivotd.drivers.sim.scene import CameraFault, load_scene
from pivotd.drivers.sim.world import SimCell
from pivotd.errors import CameraConnectionLost, CameraTimeout, ConfigError
from pivotd.protocols import Camera, Frame
from pivotd.registry import DriverContext, create_driver

ROOT = Path(__file__).resolve().parents[2]
W, H, PPMM = 800, 600, 100.0


def fast_cell(faults: list[dict[str, Any]] | None = None, **overrides: Any) -> SimCell:
    """A small-frame cell whose simulated time runs 100x faster than real time."""
    return SimCell.from_scene(small_scene(time_scale=100.0, camera_faults=faults or [],
                                          **overrides))


def camera(cell: SimCell, name: str = "x", **settings: Any) -> SimCamera:
    cam = create_driver("camera", name, {"driver": "sim", **settings},
                        DriverContext(key_path=f"cameras.{name}", sim_cell=cell))
    assert isinstance(cam, SimCamera)
    return cam


async def grab_all(cam: SimCamera, n: int, timeout_s: float = 2.0) -> list[Frame | Exception]:
    await cam.open()
    out: list[Frame | Exception] = []
    for _ in range(n):
        try:
            out.append(await cam.grab(timeout_s))
        except (CameraTimeout, CameraConnectionLost) as exc:
            out.append(exc)
    await cam.close()
    return out


def test_contract_basics() -> None:
    cell = fast_cell()
    cam = camera(cell)
    assert isinstance(cam, Camera) and cam.name == "x" and cam.view == "x"
    with pytest.raises(CameraConnectionLost, match="camera 'x': not open"):
        asyncio.run(cam.grab())
    frames = asyncio.run(grab_all(cam, 3))
    assert [f.sequence for f in frames] == [1, 2, 3]
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps) and stamps[0] >= 0.0
    for f in frames:
        assert f.camera == "x" and f.exposure_us == 2000.0
        assert f.image.dtype == np.uint8 and f.image.shape == (H, W)
    # the tip is where the true pose puts it
    truth = cell.render_view("x", noise=False).truth
    cx, cy = truth.centre_px
    assert frames[0].image[round(cy), round(cx)] < 60
    assert frames[0].image[round(cy), round(cx - truth.radius_px - 5)] > 150
    with pytest.raises(CameraConnectionLost):
        asyncio.run(cam.grab())  # closed again
    asyncio.run(cam.close())  # closing twice is fine
    assert cell.grab_counts() == {"x": 3, "y": 0}


def test_from_config_settings_and_errors() -> None:
    cell = fast_cell()
    assert camera(cell, "y").view == "y"
    assert camera(cell, "side", view="y").view == "y"
    ctx = DriverContext(key_path="cameras.x", sim_cell=cell)
    with pytest.raises(ConfigError, match=r"^cameras.x.gain: unknown key \(known here: "
                                          r"grab_timeout_s, view, windows\)$"):
        create_driver("camera", "x", {"driver": "sim", "gain": 2}, ctx)
    with pytest.raises(ConfigError, match=r"^cameras.x.view: 'z' is not one of \['x', 'y'\]$"):
        create_driver("camera", "x", {"driver": "sim", "view": "z"}, ctx)
    with pytest.raises(ConfigError, match=r"^cameras.top.view: required \(x or y\)"):
        create_driver("camera", "top", {"driver": "sim"},
                      DriverContext(key_path="cameras.top", sim_cell=cell))
    with pytest.raises(ConfigError, match="needs the simulated cell"):
        create_driver("camera", "x", {"driver": "sim"}, DriverContext(key_path="cameras.x"))


def test_configured_grab_timeout_applies_when_the_caller_gives_none() -> None:
    cell = fast_cell([{"kind": "timeout", "camera": "x", "from_grab": 1, "grabs": 1}])
    cam = create_driver("camera", "x", {"driver": "sim", "grab_timeout_s": 0.5},
                        DriverContext(key_path="cameras.x", sim_cell=cell))
    assert cam.grab_timeout_s == 0.5

    async def run() -> float:
        await cam.open()
        t0 = cell.clock.now()
        with pytest.raises(CameraTimeout, match=r"no frame within 0.5 s"):
            await cam.grab()
        return cell.clock.now() - t0

    assert 0.5 <= asyncio.run(run()) < 0.5 + 30.0


def test_two_cameras_grab_concurrently() -> None:
    cell = fast_cell()

    async def both() -> tuple[Frame, Frame]:
        cx, cy = camera(cell, "x"), camera(cell, "y")
        await cx.open()
        await cy.open()
        return await asyncio.gather(cx.grab(), cy.grab())

    fx, fy = asyncio.run(both())
    assert (fx.camera, fy.camera) == ("x", "y")
    assert not np.array_equal(fx.image, fy.image)


def test_timeout_on_the_nth_grab_waits_the_timeout_in_simulated_seconds() -> None:
    cell = fast_cell([{"kind": "timeout", "camera": "x", "from_grab": 2, "grabs": 1}])
    cam = camera(cell)

    async def run() -> tuple[list[Any], float]:
        await cam.open()
        first = await cam.grab(3.0)
        t0 = cell.clock.now()
        with pytest.raises(CameraTimeout, match=r"camera 'x': no frame within 3 s .*grab 2"):
            await cam.grab(3.0)
        waited = cell.clock.now() - t0
        third = await cam.grab(3.0)
        return [first, third], waited

    frames, waited = asyncio.run(run())
    assert 3.0 <= waited < 3.0 + 30.0  # 3 simulated s; rendering adds simulated time too
    assert [f.sequence for f in frames] == [1, 2]
    # the y camera is not affected
    assert all(isinstance(f, Frame) for f in asyncio.run(grab_all(camera(cell, "y"), 3)))


def test_slow_camera_delivers_late_or_times_out() -> None:
    cell = fast_cell([{"kind": "slow", "camera": "x", "delay_s": 1.5, "grabs": 1},
                      {"kind": "slow", "camera": "x", "delay_s": 5.0, "from_grab": 2,
                       "grabs": 1}])
    cam = camera(cell)

    async def run() -> tuple[float, float]:
        await cam.open()
        t0 = cell.clock.now()
        frame = await cam.grab(2.0)
        late = frame.timestamp - t0
        with pytest.raises(CameraTimeout, match="answers after 5 s"):
            await cam.grab(2.0)
        return late, cell.clock.now() - t0

    late, total = asyncio.run(run())
    assert late >= 1.5
    assert total >= 1.5 + 2.0


def test_disconnect_for_n_grabs() -> None:
    cell = fast_cell([{"kind": "disconnect", "camera": "y", "grabs": 2}])
    out = asyncio.run(grab_all(camera(cell, "y"), 4))
    assert [type(o).__name__ for o in out] == [
        "CameraConnectionLost", "CameraConnectionLost", "Frame", "Frame"]
    assert "simulated fault, grab 1" in str(out[0])


def image_with(kind: str, **params: Any) -> tuple[np.ndarray, np.ndarray, SimCell]:
    """(normal frame, frame with the fault on every grab) of the x camera."""
    cell = fast_cell([{"kind": kind, "camera": "x", "from_grab": 2, **params}])
    frames = asyncio.run(grab_all(camera(cell), 2))
    assert all(isinstance(f, Frame) for f in frames)
    return frames[0].image, frames[1].image, cell


def test_blank_frame() -> None:
    normal, faulty, _ = image_with("blank")
    assert normal.mean() > 150
    assert faulty.mean() < 6 and faulty.max() < 20


def test_saturated_frame() -> None:
    normal, faulty, _ = image_with("saturated")
    assert np.mean(normal == 255) < 0.001
    assert np.mean(faulty == 255) > 0.99


def test_half_exposed_frame() -> None:
    normal, faulty, _ = image_with("half_exposed")
    top, bottom = faulty[: H // 2], faulty[H // 2:]
    assert bottom.mean() < 6
    np.testing.assert_allclose(top.mean(), normal[: H // 2].mean(), atol=1.0)


def test_tool_out_of_view() -> None:
    normal, faulty, _ = image_with("out_of_view")
    assert normal.min() < 40  # the tool
    assert faulty.min() > 100  # backlight, vignetting and dust only
    assert faulty.mean() > normal.mean() + 10


def test_second_large_object() -> None:
    normal, faulty, _ = image_with("second_object")
    at = (int(0.78 * H), int(0.08 * W))
    assert normal[at] > 150 and faulty[at] < 60


def test_second_tool_like_object() -> None:
    normal, faulty, cell = image_with("second_tool", offset_mm=[0.8, 1.6])
    cx, cy = cell.render_view("x", noise=False).truth.centre_px
    other = (round(cy + 1.6 * PPMM), round(cx + 0.8 * PPMM))
    assert normal[other] > 150 and faulty[other] < 60
    dark_normal, dark_faulty = np.sum(normal < 100), np.sum(faulty < 100)
    assert dark_faulty > 1.5 * dark_normal  # a whole second tool, not a speck


def test_dust_on_the_tip() -> None:
    normal, faulty, cell = image_with("dust_on_tip", size_mm=0.05, angle_deg=0.0)
    truth = cell.render_view("x", noise=False).truth
    cx, cy = truth.centre_px
    # angle 0: the particle sits on the bottom point (image -x), protruding by its radius
    probe = (round(cy), round(cx - truth.radius_px - 0.6 * 0.05 * PPMM))
    assert normal[probe] > 150 and faulty[probe] < 100
    changed = np.abs(normal.astype(int) - faulty.astype(int)) > 40
    ys, xs = np.nonzero(changed)
    assert 0 < len(xs) < 200  # a small particle
    assert np.hypot(xs.mean() - (cx - truth.radius_px), ys.mean() - cy) < 5


def test_fault_schedules_always_nth_and_for_n() -> None:
    cell = fast_cell([
        {"kind": "blank", "camera": "x"},                              # always
        {"kind": "timeout", "camera": "y", "from_grab": 3, "grabs": 1},  # the 3rd grab
        {"kind": "saturated", "camera": "y", "from_grab": 4, "grabs": 2},  # grabs 4 and 5
    ])
    xs = asyncio.run(grab_all(camera(cell, "x"), 3))
    assert all(isinstance(f, Frame) and f.image.mean() < 6 for f in xs)
    ys = asyncio.run(grab_all(camera(cell, "y"), 6, timeout_s=0.5))
    kinds = ["timeout" if isinstance(f, CameraTimeout) else
             "saturated" if f.image.mean() > 250 else "ok" for f in ys]
    assert kinds == ["ok", "ok", "timeout", "saturated", "saturated", "ok"]


def test_faults_armed_at_run_time_count_from_then() -> None:
    cell = fast_cell()
    cam = camera(cell)
    asyncio.run(grab_all(cam, 2))
    cell.set_camera_faults([CameraFault(kind="blank", camera="x", from_grab=2, grabs=1)])
    means = [f.image.mean() for f in asyncio.run(grab_all(cam, 3))]
    assert means[0] > 150 and means[1] < 6 and means[2] > 150


def test_camera_faults_scene_file() -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "camera-faults.yaml")
    assert [f.kind for f in scene.camera_faults] == [
        "blank", "timeout", "dust_on_tip", "second_tool"]
    cell = SimCell.from_scene(scene)
    assert [f.kind for f in cell.next_grab("y")[1]] == []
    assert [f.kind for f in cell.next_grab("y")[1]] == []
    assert [f.kind for f in cell.next_grab("y")[1]] == ["timeout"]
    assert [f.kind for f in cell.next_grab("x")[1]] == []
    assert [f.kind for f in cell.next_grab("x")[1]] == ["blank"]
    for _ in range(3):
        cell.next_grab("x")
    assert [f.kind for f in cell.next_grab("x")[1]] == ["second_tool"]


def test_rendering_takes_no_simulated_time_only_the_transfer() -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "default.yaml")  # full 2448 x 2048
    cell = SimCell.from_scene(dataclasses.replace(scene, time_scale=100.0))
    cam = camera(cell)

    async def run() -> float:
        await cam.open()
        t0 = cell.clock.now()
        frame = await cam.grab()
        assert frame.timestamp >= t0
        return cell.clock.now() - t0

    elapsed = asyncio.run(run())
    assert cell.time_source is not None and cell.time_source.excluded_s > 0.02  # wall s
    # the frame costs its transfer time (0.04 s) plus thread hand-over (real ms x 100); the
    # 0.2-1 s of rendering a first frame would be 20-100 simulated s if the clock ran
    assert 0.04 <= elapsed < 10.0
    assert cell.time_source.excluded_s * 100.0 > elapsed
    assert cam.last_frame.truth is not None


def test_pausable_time_overlapping_pauses() -> None:
    from pivotd.drivers.sim.world import PausableTime

    now = [10.0]
    t = PausableTime(lambda: now[0])
    assert t() == 10.0
    with t.paused():
        now[0] = 11.0
        with t.paused():
            now[0] = 12.0
        now[0] = 13.0
        assert t() == 10.0
    assert t() == 10.0 and t.excluded_s == 3.0
    now[0] = 14.5
    assert t() == 11.5


def test_feeder_source_only_gives_frames_of_a_robot_at_rest() -> None:
    """A frame rendered across a move would be stale by the time its file is newer than the
    daemon's grab request; the feeder source skips such ticks."""
    from pivotd.drivers.sim.controller import Command

    cell = fast_cell()
    frames = cell.feed_frames()
    assert set(frames) == {"x", "y"}  # at rest at home
    home = cell.controller.true_joints
    cell.controller.write(lease_token=7, lease_s=60.0)  # the ownership lease first
    cell.controller.write(target=home.replace(x=home.x + 0.5), command=Command.MOVE, seq=1,
                          lease_token=7)
    assert cell.controller.snapshot().moving
    assert cell.feed_frames() == {}  # moving: nothing is fed
    deadline = time.monotonic() + 30.0
    while not cell.controller.snapshot().in_position:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    settled = cell.feed_frames()
    assert set(settled) == {"x", "y"}
    assert not np.array_equal(settled["y"], frames["y"]) or not np.array_equal(
        settled["x"], frames["x"])


def test_a_window_set_on_the_camera_and_refused() -> None:
    from pivotd.protocols import WindowedCamera

    cell = fast_cell()
    cam = camera(cell)
    assert isinstance(cam, WindowedCamera)
    h, w = cam.sensor_shape

    async def run() -> list[Frame]:
        await cam.open()
        whole = await cam.grab(2.0)
        assert await cam.set_window((32, 16, 128, 96)) == (32, 16, 128, 96)
        part = await cam.grab(2.0)
        # outside the sensor: refused, the window stays as it was
        assert await cam.set_window((w - 64, 0, 128, 96)) is None
        assert await cam.set_window(None) is None
        again = await cam.grab(2.0)
        await cam.close()
        return [whole, part, again]

    whole, part, again = asyncio.run(run())
    assert whole.window is None and whole.image.shape == (h, w)
    assert part.window == (32, 16, 128, 96) and part.image.shape == (96, 128)
    # the window is the frame's pixels (the tool has not moved: the same scene, fresh noise)
    diff = part.image.astype(float) - again.image[16:112, 32:160]
    assert np.abs(diff).mean() < 4.0
    assert again.window is None and again.image.shape == (h, w)
    assert cam.windows_set == 2
    refusing = camera(fast_cell(), windows=False)
    assert asyncio.run(refusing.set_window((32, 16, 128, 96))) is None
    assert refusing.window is None
    with pytest.raises(ConfigError, match="windows"):
        camera(fast_cell(), windows="sometimes")
