"""Basler driver on the pylon camera emulator: selection, settings, faults, missing pypylon."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from camera_support import HEIGHT, WIDTH, feeder_for, rendered_frame, run

from pivotd.errors import (
    BadFrame,
    CameraConnectionLost,
    CameraDriverMissing,
    CameraTimeout,
    ConfigError,
)
from pivotd.registry import DriverContext, create_driver, driver_class


@pytest.fixture(autouse=True)
def emulator(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYLON_CAMEMU", "2")


def make(settings: dict, name: str = "x"):
    ctx = DriverContext(key_path=f"cameras.{name}")
    return create_driver("camera", name, {"driver": "basler", **settings}, ctx)


def test_missing_pypylon_gives_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pypylon", None)  # makes `import pypylon` fail
    monkeypatch.delitem(sys.modules, "pivotd.drivers.camera.basler", raising=False)
    with pytest.raises(CameraDriverMissing) as err:
        driver_class("camera", "basler", "x")
    assert str(err.value) == "camera 'x' uses driver 'basler': install pivotd[basler]"
    assert err.value.code == 304


def test_fed_rendered_frames_are_grabbed_pixel_exact_on_two_cameras(tmp_path: Path) -> None:
    feeder = feeder_for(tmp_path)
    cameras = {
        name: make({"serial_number": serial, "emulator_image_folder": str(feeder.folders[name]),
                    "roi": {"width": WIDTH, "height": HEIGHT}}, name)
        for name, serial in (("x", "0815-0000"), ("y", "0815-0001"))
    }

    async def scenario() -> None:
        for camera in cameras.values():
            await camera.open()
        try:
            for step in range(3):
                feeder.current.update(x=rendered_frame(10 + step), y=rendered_frame(20 + step))
                feeder.feed_once()
                frames = {n: await c.grab() for n, c in cameras.items()}
                np.testing.assert_array_equal(frames["x"].image, rendered_frame(10 + step))
                np.testing.assert_array_equal(frames["y"].image, rendered_frame(20 + step))
                assert frames["x"].sequence == step + 1
            assert cameras["y"].serial_number == "0815-0001"
        finally:
            for camera in cameras.values():
                await camera.close()

    run(scenario())


def test_without_a_roi_the_emulator_delivers_the_whole_fed_frame(tmp_path: Path) -> None:
    """The emulator's default ROI would crop the fed frame; the driver sizes it to the file."""
    feeder = feeder_for(tmp_path)
    camera = make({"serial_number": "0815-0000", "emulator_image_folder":
                   str(feeder.folders["x"])})

    async def scenario() -> np.ndarray:
        await camera.open()
        try:
            return (await camera.grab()).image
        finally:
            await camera.close()

    image = run(scenario())
    assert image.shape == (HEIGHT, WIDTH)
    np.testing.assert_array_equal(image, rendered_frame(0))


def test_select_by_index_and_unknown_serial() -> None:
    async def scenario() -> None:
        camera = make({"index": 1})
        await camera.open()
        try:
            assert camera.serial_number == "0815-0001"
        finally:
            await camera.close()
        with pytest.raises(CameraConnectionLost, match=r"no Basler camera with serial 1234 "
                                                       r"\(found: 0815-0000, 0815-0001\)"):
            await make({"serial_number": "1234"}).open()
        with pytest.raises(CameraConnectionLost, match=r"#5 not found \(2 found"):
            await make({"index": 5}).open()

    run(scenario())


def test_roi_exposure_and_gain_reach_the_camera() -> None:
    settings = {"serial_number": "0815-0000", "exposure_us": 2500.0, "gain_db": 6.0,
                "roi": {"offset_x": 16, "offset_y": 8, "width": 200, "height": 100}}

    async def scenario() -> None:
        camera = make(settings)
        await camera.open()
        try:
            device = camera.instant_camera
            assert (device.OffsetX.Value, device.OffsetY.Value) == (16, 8)
            assert (device.Width.Value, device.Height.Value) == (200, 100)
            assert device.ExposureTimeAbs.Value == pytest.approx(2500.0)
            assert device.Gain.Value == pytest.approx(6.0, abs=0.01)
            assert device.PixelFormat.Value == "Mono8"
            assert (device.TriggerMode.Value, device.TriggerSource.Value) == ("On", "Software")
            frames = [await camera.grab(timeout_s=1.0) for _ in range(3)]  # test images
        finally:
            await camera.close()
        assert all(f.image.shape == (100, 200) and f.image.dtype == np.uint8 for f in frames)
        assert [f.exposure_us for f in frames] == [pytest.approx(2500.0)] * 3
        assert [f.sequence for f in frames] == [1, 2, 3]

    run(scenario())


def test_roi_outside_the_sensor_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"cameras\.x\.roi\.width: 5000 is outside the "
                                          r"camera's range \[\d+, 4096\]"):
        run(make({"serial_number": "0815-0000", "roi": {"width": 5000}}).open())


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"serial": "0815-0000"}, r"cameras\.x\.serial: unknown key"),
        ({"roi": {"w": 3}}, r"cameras\.x\.roi\.w: unknown key"),
        ({"exposure_us": 0.0}, r"cameras\.x\.exposure_us: 0.0 us is below the minimum"),
        ({"gain_db": 1.0, "gain_raw": 200}, "gain_db or gain_raw, not both"),
    ],
)
def test_settings_errors_name_the_key(settings: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make(settings)


def test_missing_emulator_folder_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"emulator_image_folder: .*nowhere does not exist"):
        run(make({"emulator_image_folder": str(tmp_path / "nowhere")}).open())


def test_fed_image_of_the_wrong_size_is_bad_frame(tmp_path: Path) -> None:
    feeder = feeder_for(tmp_path)
    camera = make({"serial_number": "0815-0000", "emulator_image_folder": str(feeder.folders["x"]),
                   "roi": {"width": WIDTH, "height": HEIGHT}})

    async def scenario() -> None:
        await camera.open()
        try:
            await camera.grab()
            feeder.write("x", rendered_frame(1, width=160, height=120))
            with pytest.raises(BadFrame, match="frame is 160x120 px, expected 320x240 px"):
                await camera.grab()
            feeder.write("x", rendered_frame(2))  # the camera recovers with a good file
            np.testing.assert_array_equal((await camera.grab()).image, rendered_frame(2))
        finally:
            await camera.close()

    run(scenario())


def test_failed_buffer_is_bad_frame_and_the_next_grab_works(tmp_path: Path) -> None:
    feeder = feeder_for(tmp_path)
    camera = make({"serial_number": "0815-0000", "emulator_image_folder": str(feeder.folders["x"]),
                   "roi": {"width": WIDTH, "height": HEIGHT}})

    async def scenario() -> None:
        await camera.open()
        try:
            device = camera.instant_camera  # no grab is running: safe to touch
            device.ForceFailedBufferCount.Value = 1
            device.ForceFailedBuffer.Execute()
            with pytest.raises(BadFrame, match="grab failed: The buffer was incompletely grabbed"):
                await camera.grab()
            np.testing.assert_array_equal((await camera.grab()).image, rendered_frame(0))
        finally:
            await camera.close()

    run(scenario())


def test_continuous_acquisition_timeout_drops_the_late_frame() -> None:
    # Without an emulator folder the driver keeps acquisition running (the real-camera path);
    # a frame that arrives after a timed-out grab must not be returned by the next grab.
    camera = make({"serial_number": "0815-0000", "exposure_us": 400_000.0,
                   "roi": {"width": 64, "height": 48}})

    async def scenario() -> None:
        await camera.open()
        try:
            start = time.monotonic()
            with pytest.raises(CameraTimeout):
                await camera.grab(timeout_s=0.1)
            assert time.monotonic() - start < 0.3
            await asyncio.sleep(0.5)  # the late frame is now queued
            start = time.monotonic()
            frame = await camera.grab(timeout_s=2.0)
            assert time.monotonic() - start > 0.3  # a fresh exposure, not the queued frame
            assert frame.sequence == 1 and frame.image.shape == (48, 64)
        finally:
            await camera.close()

    run(scenario())



def test_simulated_cell_feeds_the_emulator_pixel_exact(tmp_path: Path) -> None:
    # The issue-4 chain: the simulated cell renders both views at the robot's true pose, the
    # feeder writes them for the pylon emulator, and the Basler driver grabs exactly them.
    from pivotd.drivers.sim.feeder import FrameFeeder
    from pivotd.drivers.sim.scene import scene_from_mapping
    from pivotd.drivers.sim.world import SimCell

    small = {"width_px": 400, "height_px": 300, "ppmm": 40.0}
    cell = SimCell.from_scene(scene_from_mapping({"cameras": {"x": small, "y": small}}))
    written: list[dict[str, np.ndarray]] = []

    def source() -> dict[str, np.ndarray]:
        frames = cell.feed_frames()
        written.append(frames)
        return frames

    feeder = FrameFeeder(source, {v: tmp_path / "emu" / v for v in ("x", "y")})
    cameras = {
        name: make({"serial_number": serial, "emulator_image_folder": str(feeder.folders[name]),
                    "roi": {"width": 400, "height": 300}}, name)
        for name, serial in (("x", "0815-0000"), ("y", "0815-0001"))
    }

    async def scenario() -> list[dict[str, np.ndarray]]:
        grabbed = []
        for camera in cameras.values():
            await camera.open()
        try:
            for _ in range(2):
                feeder.feed_once()
                grabbed.append({n: (await c.grab()).image for n, c in cameras.items()})
        finally:
            for camera in cameras.values():
                await camera.close()
            await cell.stop()
        return grabbed

    grabbed = run(scenario())
    assert len(written) == 2
    for fed, got in zip(written, grabbed, strict=True):
        for view in ("x", "y"):
            np.testing.assert_array_equal(got[view], fed[view])
    assert not np.array_equal(grabbed[0]["x"], grabbed[1]["x"])  # fresh noise on every frame
    assert grabbed[0]["x"].min() < 60 < 200 < grabbed[0]["x"].max()  # the tool is in view


def test_a_tip_window_set_on_the_camera() -> None:
    from pivotd.protocols import WindowedCamera

    settings = {"serial_number": "0815-0000",
                "roi": {"offset_x": 16, "offset_y": 8, "width": 400, "height": 300}}

    async def scenario() -> None:
        camera = make(settings)
        assert isinstance(camera, WindowedCamera)
        await camera.open()
        try:
            device = camera.instant_camera
            whole = await camera.grab(timeout_s=1.0)
            # (x0, y0) within the configured ROI; an odd offset is widened to the increment
            got = await camera.set_window((33, 20, 101, 64))
            assert got is not None
            x0, y0, w, h = got
            assert x0 <= 33 and y0 <= 20 and x0 + w >= 134 and y0 + h >= 84
            assert (device.OffsetX.Value, device.OffsetY.Value) == (16 + x0, 8 + y0)
            assert (device.Width.Value, device.Height.Value) == (w, h)
            part = await camera.grab(timeout_s=1.0)
            # beyond the configured ROI: refused, the window stays
            assert await camera.set_window((350, 0, 100, 100)) is None
            assert await camera.set_window(None) is None
            again = await camera.grab(timeout_s=1.0)
            assert (device.OffsetX.Value, device.Width.Value) == (16, 400)
        finally:
            await camera.close()
        assert whole.window is None and whole.image.shape == (300, 400)
        assert part.window == got and part.image.shape == (h, w)
        assert again.window is None and again.image.shape == (300, 400)

    run(scenario())


def test_fed_images_refuse_a_window(tmp_path: Path) -> None:
    feeder = feeder_for(tmp_path)
    camera = make({"serial_number": "0815-0000", "emulator_image_folder":
                   str(feeder.folders["x"])})

    async def scenario() -> None:
        await camera.open()
        try:
            assert await camera.set_window((0, 0, 64, 64)) is None
            assert camera.window is None
        finally:
            await camera.close()

    run(scenario())
