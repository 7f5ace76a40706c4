"""Devices (one shared simulated cell, health flags) and the service's pure helpers."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from pivotd.config import load_config
from pivotd.daemon.service import (
    _ToolState,
    cell_setup,
    load_job_maker,
    transform_from_document,
)
from pivotd.devices import HealthTrackedCamera, open_cameras, open_devices, open_robot
from pivotd.errors import CameraConnectionLost, ConfigError
from pivotd.protocols import Frame
from tests.lean import ONE_PROCESS_SETS

REPO = Path(__file__).resolve().parents[2]
FAST = REPO / "config" / "scenes" / "fast.yaml"


def _sim_config(tmp_path: Path, *extra: str):
    return load_config(REPO / "config" / "pivotd.yaml",
                       [*ONE_PROCESS_SETS, f"sim.scene={FAST}", f"state_dir={tmp_path}", *extra])


def test_one_simulated_cell_is_shared_and_health_follows_the_devices(tmp_path: Path) -> None:
    config = _sim_config(tmp_path)
    devices = open_devices(config)
    cell = devices.sim_cell
    assert cell is not None
    assert devices.robot.controller is cell.controller  # type: ignore[attr-defined]

    async def scenario() -> None:
        assert not devices.healthy()
        await devices.connect_all()
        assert devices.connected and devices.robot_ok
        assert devices.camera_ok == {"x": True, "y": True}
        assert await devices.refresh_health()
        frame = await devices.cameras["x"].grab(5.0)
        assert frame.image.shape == (2048, 2448) and frame.image.dtype == np.uint8
        assert cell.grab_counts()["x"] == 1  # the camera rendered the shared cell
        await devices.stop_robot()
        await devices.close_all()
        await devices.close_all()  # twice is fine
        assert not devices.connected and not devices.robot_ok
        assert devices.camera_ok == {"x": False, "y": False}
        assert not await devices.refresh_health()

    asyncio.run(scenario())


def test_open_robot_and_cameras_alone_build_their_own_cell(tmp_path: Path) -> None:
    config = _sim_config(tmp_path)
    robot = open_robot(config)
    cameras = open_cameras(config)
    assert set(cameras) == {"x", "y"}
    assert robot.name == "robot"
    # both cameras share one cell; a separate open_robot call without sim_cell builds its own
    # (open_devices shares one between all three)
    assert cameras["x"].cell is cameras["y"].cell  # type: ignore[attr-defined]
    assert robot.controller is not cameras["x"].cell.controller  # type: ignore[attr-defined]


def test_a_driver_setting_error_names_the_key(tmp_path: Path) -> None:
    config = _sim_config(tmp_path, "robot.bogus=1")
    with pytest.raises(ConfigError) as err:
        open_devices(config)
    assert str(err.value).startswith("robot.bogus: unknown key")


class _LosingCamera:
    name = "x"

    def __init__(self) -> None:
        self.fail = False

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def grab(self, timeout_s: float = 2.0, not_before: float | None = None) -> Frame:
        if self.fail:
            raise CameraConnectionLost("x: gone")
        return Frame(np.zeros((2, 2), np.uint8), 0.0, "x", 1.0, 1)


def test_health_tracked_camera_marks_a_lost_device() -> None:
    flags: dict[str, bool] = {}
    inner = _LosingCamera()
    cam = HealthTrackedCamera(inner, flags)

    async def scenario() -> None:
        await cam.open()
        assert flags == {"x": True}
        inner.fail = True
        with pytest.raises(CameraConnectionLost):
            await cam.grab()
        assert flags == {"x": False}
        inner.fail = False
        await cam.grab()
        assert flags == {"x": True}

    asyncio.run(scenario())
    assert cam.fail is False  # other attributes are the driver's


def test_cell_setup_from_the_cell_config(tmp_path: Path) -> None:
    config = _sim_config(tmp_path, "cell.cameras.x.ppmm=360", "cell.cameras.y.ppmm=300",
                         "cell.cameras.y.image_y_sign=-1", "cell.reference_point_mm=[1, 2, 3]")

    class _Robot:
        limits = None

    setup = cell_setup(config, _Robot())
    assert setup.reference_point_mm == (1.0, 2.0, 3.0)
    assert setup.y_scale == pytest.approx(1.2)
    assert setup.mapping.ppmm == 360.0
    assert (setup.mapping.image_y_sign_x, setup.mapping.image_y_sign_y) == (1, -1)
    # robot x from x-camera image y: sign / ppmm
    assert setup.mapping.matrix[0, 0] == pytest.approx(1 / 360)
    assert setup.mapping.matrix[1, 1] == pytest.approx(-1 / 360)


def test_stored_transform_round_trip() -> None:
    m = np.arange(12, dtype=float).reshape(3, 4)
    t = transform_from_document({"transform": m.tolist(), "rms_mm": 0.001,
                                 "max_residual_mm": 0.002, "residuals_mm": [[0, 0, 0.001]]})
    assert np.allclose(t.matrix, m) and t.rms_mm == 0.001 and t.residuals_mm.shape == (1, 3)
    assert transform_from_document(None) is None
    assert transform_from_document({"transform": [[1, 2]]}) is None


def test_calibrated_tcp_per_tool_from_the_history() -> None:
    history = [
        {"job_id": 1, "code": 0, "tool_id": 1, "tcp_mm": [0.1, 0.2, -120.5]},
        {"job_id": 1, "code": 403, "tool_id": 1, "tcp_mm": None},
        {"job_id": 2, "code": 0, "tool_id": 1, "tcp_mm": [9, 9, 9]},  # verify: not a calibration
        {"job_id": 1, "code": 0, "tool_id": 2, "tcp_mm": [0, 0, -90]},
    ]
    state = _ToolState.from_history(history)
    assert state.calibrated_tcp_mm == {1: (0.1, 0.2, -120.5), 2: (0.0, 0.0, -90.0)}
    state.note({"job_id": 1, "code": 0, "tool_id": 1, "tcp_mm": [1, 1, -121]})
    assert state.calibrated_tcp_mm[1] == (1.0, 1.0, -121.0)


def test_job_factory_spec_errors() -> None:
    assert callable(load_job_maker("tests.daemon_service.fake_jobs:make_job"))
    for spec, reason in [("nocolon", "expected module:function"),
                         ("no.such.module:f", "cannot import no.such.module"),
                         ("tests.daemon_service.fake_jobs:nothing", "nothing is not a function")]:
        with pytest.raises(ConfigError) as err:
            load_job_maker(spec)
        assert reason in str(err.value)
