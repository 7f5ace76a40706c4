"""GenICam driver on the GenTL simulator of the genicam wheel (viky.cti), and Mono8 conversion."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from camera_support import run

from pivotd.drivers.camera.genicam import simulator_cti, to_mono8
from pivotd.errors import BadFrame, CameraConnectionLost, CameraDriverMissing, ConfigError
from pivotd.registry import DriverContext, create_driver, driver_class


def make(settings: dict, name: str = "x"):
    ctx = DriverContext(key_path=f"cameras.{name}")
    return create_driver("camera", name, {"driver": "genicam", **settings}, ctx)


def test_missing_harvesters_gives_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    monkeypatch.delitem(sys.modules, "pivotd.drivers.camera.genicam", raising=False)
    with pytest.raises(CameraDriverMissing) as err:
        driver_class("camera", "genicam", "y")
    assert str(err.value) == "camera 'y' uses driver 'genicam': install pivotd[genicam]"


def test_simulator_is_the_cti_inside_the_genicam_wheel() -> None:
    import genicam

    cti = simulator_cti()
    assert cti.suffix == ".cti" and cti.parent == Path(genicam.__file__).parent


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({}, r"cameras\.x\.cti: required .*simulator: true"),
        ({"cti": "/opt/x.cti", "simulator": True}, "cti or simulator: true, not both"),
        ({"simulator": True, "trigger": "hardware"}, r"cameras\.x\.trigger: 'hardware' is not"),
        ({"simulator": True, "exposure": 5}, r"cameras\.x\.exposure: unknown key"),
    ],
)
def test_settings_errors_name_the_key(settings: dict, message: str) -> None:
    # A real cell never falls back to the simulator: without cti and simulator it is an error.
    with pytest.raises(ConfigError, match=message):
        make(settings)


def test_missing_cti_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"cameras\.x\.cti: .*none\.cti does not exist"):
        run(make({"cti": str(tmp_path / "none.cti")}).open())


def test_select_by_serial_and_index_two_cameras_share_the_producer() -> None:
    async def scenario() -> None:
        first = make({"simulator": True, "serial_number": "1", "frame_rate_hz": 200.0}, "x")
        second = make({"simulator": True, "index": 2, "frame_rate_hz": 200.0}, "y")
        await first.open()
        await second.open()
        try:
            assert (first.serial_number, second.serial_number) == ("1", "2")
            assert (first.trigger_mode, second.trigger_mode) == ("free_run", "free_run")
            a, b = await first.grab(), await second.grab()
            assert a.image.shape == b.image.shape == (400, 400)
            await first.close()
            frame = await second.grab()  # the shared producer stays loaded for the other
            assert frame.sequence == 2 and frame.camera == "y"
        finally:
            await first.close()
            await second.close()
        with pytest.raises(CameraConnectionLost, match=r"no device with serial 7 on viky.cti "
                                                       r"\(found: 0, 1, 2\)"):
            await make({"simulator": True, "serial_number": "7"}).open()

    run(scenario())


def test_colour_pixel_format_is_converted_to_mono8() -> None:
    async def scenario() -> np.ndarray:
        camera = make({"simulator": True, "pixel_format": "RGBa8", "frame_rate_hz": 200.0})
        await camera.open()
        try:
            assert camera.node_map.PixelFormat.value == "RGBa8"
            return (await camera.grab()).image
        finally:
            await camera.close()

    image = run(scenario())
    assert image.dtype == np.uint8 and image.shape == (400, 400)
    assert image.min() < 100 < 200 < image.max()  # the simulator's ball on a light background


def test_unoffered_pixel_format_and_software_trigger_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"pixel_format: Mono12 is not offered \(device offers "
                                          r"RGBa8, Mono8\)"):
        run(make({"simulator": True, "pixel_format": "Mono12"}).open())
    with pytest.raises(ConfigError, match=r"trigger: device 0 has no TriggerSoftware node"):
        run(make({"simulator": True, "trigger": "software"}).open())


def test_exposure_without_a_node_is_skipped_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    async def scenario() -> float:
        camera = make({"simulator": True, "exposure_us": 5000.0, "frame_rate_hz": 200.0})
        await camera.open()
        try:
            return (await camera.grab()).exposure_us
        finally:
            await camera.close()

    with caplog.at_level(logging.WARNING, logger="pivotd.camera.genicam"):
        exposure = run(scenario())
    assert exposure == 0.0  # unknown: the simulator has no exposure node
    assert "has no ExposureTime/ExposureTimeAbs node; exposure_us ignored" in caplog.text


# --- pixel format conversion (pure) -----------------------------------------------------
GREY = (np.arange(12, dtype=np.uint8).reshape(3, 4) * 20)


@pytest.mark.parametrize("bits", [10, 12, 16])
def test_wide_mono_keeps_the_high_bits(bits: int) -> None:
    wide = (GREY.astype(np.uint16) << (bits - 8)) + (1 << (bits - 8)) - 1  # low bits set
    np.testing.assert_array_equal(to_mono8(wide.ravel(), 4, 3, f"Mono{bits}"), GREY)


def test_colour_formats_become_luma() -> None:
    rgb = np.dstack([GREY, GREY, GREY])
    for fmt, pixels in (("RGB8", rgb), ("BGR8", rgb),
                        ("RGBa8", np.dstack([rgb, np.full_like(GREY, 255)]))):
        np.testing.assert_array_equal(to_mono8(pixels.ravel(), 4, 3, fmt), GREY)
    red = np.zeros((3, 4, 3), np.uint8)
    red[..., 0] = 200
    expected = cv2.cvtColor(red, cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(to_mono8(red.ravel(), 4, 3, "RGB8"), expected)
    assert expected[0, 0] == round(0.299 * 200)  # R weighted as red, not as blue


def test_bayer_is_demosaiced_to_grey() -> None:
    flat = np.full((8, 8), 120, np.uint8)  # a uniform scene gives a uniform grey
    for fmt in ("BayerRG8", "BayerBG8", "BayerGR8", "BayerGB8"):
        out = to_mono8(flat.ravel(), 8, 8, fmt)
        assert out.shape == (8, 8) and np.all(np.abs(out.astype(int) - 120) <= 1)


def test_unconvertible_buffers_are_bad_frames() -> None:
    with pytest.raises(BadFrame, match="Mono12Packed cannot be converted"):
        to_mono8(np.zeros(18, np.uint8), 4, 3, "Mono12Packed")
    with pytest.raises(BadFrame, match=r"Mono8 buffer of 10 elements is not 4x3 px"):
        to_mono8(np.zeros(10, np.uint8), 4, 3, "Mono8")


def test_a_device_without_offsets_refuses_a_window_and_keeps_the_whole_frame(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from pivotd.protocols import WindowedCamera

    async def scenario() -> tuple:
        camera = make({"simulator": True, "frame_rate_hz": 200.0})
        assert isinstance(camera, WindowedCamera)
        await camera.open()
        try:
            got = await camera.set_window((32, 16, 128, 96))
            frame = await camera.grab()
            return got, camera.window, frame
        finally:
            await camera.close()

    with caplog.at_level(logging.INFO, logger="pivotd.camera.genicam"):
        got, window, frame = run(scenario())
    assert got is None and window is None  # viky has Width/Height but no OffsetX/OffsetY
    assert frame.window is None and frame.image.shape == (400, 400)
    assert "has no OffsetX/OffsetY: the tip window is cut from whole frames" in caplog.text


def test_a_frame_of_another_size_than_the_window_is_a_bad_frame() -> None:
    async def scenario() -> None:
        camera = make({"simulator": True, "frame_rate_hz": 200.0})
        await camera.open()
        try:
            assert (await camera.grab()).image.shape == (400, 400)
            camera.node_map.Width.value = 320  # changed behind the driver's back
            with pytest.raises(BadFrame, match=r"frame of 320 x 400 px, 400 x 400 px "
                                               r"expected \(the window set\)"):
                for _ in range(5):  # the device applies it from a frame on
                    await camera.grab()
        finally:
            await camera.close()

    run(scenario())


class _Node:
    """A GenICam integer node: value, increment, writable while acquiring or not."""

    def __init__(self, log: list, name: str, value: int, inc: int, maximum: int,
                 locked_while_acquiring: bool, device: _Device) -> None:
        self._log, self._name, self._value = log, name, value
        self.inc, self._max, self._locked = inc, maximum, locked_while_acquiring
        self._device = device
        self.refuse: set[int] = set()  # values the device refuses (OutOfRange)
        self.applies = 1  # the device silently rounds written values down to multiples of this
        self.node = self

    def get_access_mode(self) -> int:
        from genicam.genapi import EAccessMode

        return EAccessMode.RO if self._locked and self._device.acquiring else EAccessMode.RW

    @property
    def value(self) -> int:
        return self._value

    @value.setter
    def value(self, v: int) -> None:
        from genicam.genapi import AccessException, OutOfRangeException

        if self._locked and self._device.acquiring:
            raise AccessException(f"{self._name} is locked while acquiring")
        if v % self.inc or not 0 <= v <= self._max or v in self.refuse:
            raise OutOfRangeException(f"{self._name} {v}")
        self._log.append((self._name, v))
        self._value = v - v % self.applies


class _Device:
    """A fake acquirer with OffsetX/OffsetY (writable while acquiring), Width/Height (locked)."""

    def __init__(self) -> None:
        self.log: list = []
        self.acquiring = True
        spec = {"OffsetX": (8, 4, 2000, False), "OffsetY": (4, 2, 2000, False),
                "Width": (640, 16, 640, True), "Height": (480, 8, 480, True)}
        self.nodes = {n: _Node(self.log, n, v, inc, mx, locked, self)
                      for n, (v, inc, mx, locked) in spec.items()}
        self.remote_device = self

    @property
    def node_map(self) -> _Device:
        return self

    def has_node(self, name: str) -> bool:
        return name in self.nodes

    def __getattr__(self, name: str):  # noqa: ANN204 - node lookup as harvesters does
        try:
            return self.__dict__["nodes"][name]
        except KeyError:
            raise AttributeError(name) from None

    def is_acquiring(self) -> bool:
        return self.acquiring

    def stop(self) -> None:
        self.log.append("stop")
        self.acquiring = False

    def start(self) -> None:
        self.log.append("start")
        self.acquiring = True


def _camera_on_a_device():  # noqa: ANN202 - (GenicamCamera, _Device)
    """The driver as opened on a _Device: a 640 x 480 frame at OffsetX 8, OffsetY 4."""
    from pivotd.drivers.camera.genicam import GenicamCamera, GenicamSettings

    camera = GenicamCamera("x", GenicamSettings(simulator=True))
    device = _Device()
    camera._acquirer = device
    camera._frame_shape, camera._frame_offset = (480, 640), (8, 4)
    return camera, device


def test_the_window_is_widened_to_the_increments_and_moves_without_a_stop() -> None:
    camera, device = _camera_on_a_device()
    # x0 33 -> 32 (OffsetX 8 + x0 on multiples of 4), y0 21 -> 20 (of 2); the size up to 16 / 8
    assert camera._set_window_blocking((33, 21, 101, 63)) == (32, 20, 112, 64)
    assert device.log == ["stop", ("OffsetX", 8), ("OffsetY", 4), ("Width", 112),
                          ("Height", 64), ("OffsetX", 40), ("OffsetY", 24), "start"]
    assert camera._expected_shape == (64, 112)
    # the same size elsewhere: the offsets alone, while acquiring
    device.log.clear()
    assert camera._set_window_blocking((100, 200, 112, 64)) == (100, 200, 112, 64)
    assert device.log == [("OffsetX", 108), ("OffsetY", 204)]
    # a smaller window keeps the size (no stop); near the frame's edge it is moved inside
    device.log.clear()
    assert camera._set_window_blocking((600, 10, 30, 20)) == (528, 10, 112, 64)
    assert device.log == [("OffsetX", 536), ("OffsetY", 14)] and device.acquiring
    # a larger one grows it: the acquisition stopped around the resize
    device.log.clear()
    assert camera._set_window_blocking((0, 0, 200, 100)) == (0, 0, 208, 104)
    assert device.log[0] == "stop" and device.log[-1] == "start"
    # outside the frame: refused, nothing written
    device.log.clear()
    assert camera._set_window_blocking((600, 0, 100, 100)) is None and device.log == []
    # the whole frame again
    assert camera._set_window_blocking(None) == (0, 0, 640, 480)
    assert (device.Width.value, device.Height.value, device.OffsetX.value,
            device.OffsetY.value) == (640, 480, 8, 4)
    assert camera._expected_shape == (480, 640) and device.acquiring


def test_a_window_the_device_adjusts_is_labelled_where_it_is() -> None:
    camera, device = _camera_on_a_device()
    # the device reports an OffsetX increment of 4 and applies 32: OffsetX 40 becomes 32
    device.nodes["OffsetX"].applies = 32
    assert camera._set_window_blocking((33, 21, 101, 63)) == (24, 20, 112, 64)
    assert device.OffsetX.value == 32
    # rounded below the frame's own offset: the window would leave the frame, refused
    device.log.clear()
    assert camera._set_window_blocking((4, 0, 112, 64)) is None  # OffsetX 12 -> 0 < 8
    assert device.log[:3] == [("OffsetX", 12), ("OffsetY", 4), ("OffsetX", 8)]  # restoring


def test_a_refused_window_value_restores_the_whole_frame() -> None:
    camera, device = _camera_on_a_device()
    assert camera._set_window_blocking((0, 0, 64, 64)) == (0, 0, 64, 64)
    device.nodes["Height"].refuse = {96}
    device.log.clear()
    assert camera._set_window_blocking((16, 16, 64, 90)) is None  # height 96 refused
    # the frame's offsets and size are written back, the acquisition runs again
    assert device.log[-5:] == [("OffsetX", 8), ("OffsetY", 4), ("Width", 640), ("Height", 480),
                               "start"]
    assert camera._expected_shape == (480, 640) and device.acquiring
