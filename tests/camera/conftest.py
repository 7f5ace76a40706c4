"""Camera backends for the contract suite (python-can back2back pattern).

Each backend fixture yields a :class:`Backend` that builds cameras of one driver through the
registry, so the same contract tests in test_contract.py run against every driver:

* ``folder``: files fed by the FrameFeeder into a temporary folder;
* ``basler``: the pylon camera emulator (PYLON_CAMEMU), fed by the FrameFeeder;
* ``genicam``: harvesters on the GenTL simulator (viky.cti) shipped in the genicam wheel;
* ``sim``: the simulated cell's in-process camera (drivers/sim/camera.py) on a small scene;
  its timeouts come from the scene's ``camera_faults``.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from camera_support import HEIGHT, WIDTH, Backend, feeder_for

from pivotd.registry import DriverContext


@pytest.fixture
def folder_backend(tmp_path: Path) -> Backend:
    feeder = feeder_for(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    return Backend(
        driver="folder",
        settings=lambda n: {"folder": str(feeder.folders[n]), "settle_s": 0.0,
                            "width": WIDTH, "height": HEIGHT},
        stalled_settings=lambda n: {"folder": str(empty)},
        shape=(HEIGHT, WIDTH),
        feed=lambda n, img: feeder.write(n, img) and None,
    )


EMULATOR_SERIALS = {"x": "0815-0000", "y": "0815-0001"}


@pytest.fixture
def basler_backend(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Backend:
    # pypylon 26.10 reads PYLON_CAMEMU on every device enumeration (checked), so setting it per
    # test is enough and leaves the rest of the suite (and any subprocess) untouched.
    monkeypatch.setenv("PYLON_CAMEMU", "2")
    feeder = feeder_for(tmp_path)

    def settings(name: str) -> dict:
        return {"serial_number": EMULATOR_SERIALS[name],
                "emulator_image_folder": str(feeder.folders[name]),
                "roi": {"width": WIDTH, "height": HEIGHT}}

    return Backend(
        driver="basler",
        settings=settings,
        # The emulator honours the exposure time: a 0.8 s exposure outlasts a 0.3 s timeout.
        stalled_settings=lambda n: {**settings(n), "exposure_us": 800_000.0},
        shape=(HEIGHT, WIDTH),
        feed=lambda n, img: feeder.write(n, img) and None,
    )


VIKY_SERIALS = {"x": "0", "y": "1"}
VIKY_SHAPE = (400, 400)  # the simulator's default Width x Height


@pytest.fixture
def genicam_backend() -> Backend:
    def settings(name: str) -> dict:
        return {"simulator": True, "serial_number": VIKY_SERIALS[name], "frame_rate_hz": 200.0}

    return Backend(
        driver="genicam",
        settings=settings,
        # Free run skips the first frame after the grab starts: at 1 Hz a grab needs > 1 s.
        stalled_settings=lambda n: {**settings(n), "frame_rate_hz": 1.0},
        shape=VIKY_SHAPE,
    )


SMALL_CAMERA = {"width_px": WIDTH, "height_px": HEIGHT, "ppmm": 40.0}


@pytest.fixture
def sim_backend() -> Iterator[Backend]:
    from pivotd.drivers.sim.scene import scene_from_mapping
    from pivotd.drivers.sim.world import SimCell

    cells: list[SimCell] = []

    def cell_context(faults: list[dict[str, Any]]) -> Callable[[str], DriverContext]:
        scene = scene_from_mapping({"cameras": {"x": SMALL_CAMERA, "y": SMALL_CAMERA},
                                    "camera_faults": faults})
        cell = SimCell.from_scene(scene)  # time_scale 1: simulated time is real time
        cells.append(cell)
        return lambda name: DriverContext(key_path=f"cameras.{name}", sim_cell=cell)

    yield Backend(
        driver="sim",
        settings=lambda n: {},
        stalled_settings=lambda n: {},
        shape=(HEIGHT, WIDTH),
        context=cell_context([]),
        stalled_context=cell_context([{"kind": "timeout", "camera": "both"}]),
    )
    for cell in cells:
        asyncio.run(cell.stop())


BACKENDS = ["folder", "basler", "genicam", "sim"]
FED_BACKENDS = ["folder", "basler"]  # backends whose frames the tests choose (the feeder)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> Backend:
    return request.getfixturevalue(f"{request.param}_backend")


@pytest.fixture(params=FED_BACKENDS)
def fed_backend(request: pytest.FixtureRequest) -> Backend:
    return request.getfixturevalue(f"{request.param}_backend")
