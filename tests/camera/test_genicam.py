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
