"""Fixtures of the end-to-end tests: the cross-process cell shared by a test module.

``cross_cell``: `pivotd sim-cell` (the robot controller on Modbus TCP, both cameras' frames
rendered into a folder) and `pivotd run` with the ``modbus-tcp`` robot driver and folder
cameras on those frames, each in its own process group on 127.0.0.1; both are stopped (SIGTERM,
then SIGKILL) when the module ends, whatever happened.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from .e2e_support import FEEDER_SCENE, DaemonProc, SimCellProc, true_tcp_mm, write_daemon_config


@dataclass
class CrossCell:
    folder: Path
    sim: SimCellProc
    daemon: DaemonProc
    truth: tuple[float, float, float]
    results: dict[str, Any] = field(default_factory=dict)


# module scope: its only users are tests/e2e/test_calibration.py's tests, which run together
# on one worker (xdist_group); the sim-cell renders frames all the time it is up (~half a
# core), so it ends with the module, not with the session
@pytest.fixture(scope="module")
def cross_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CrossCell]:
    folder = tmp_path_factory.mktemp("cross-cell")
    procs: list[Any] = []
    try:
        sim = SimCellProc(folder, FEEDER_SCENE)
        procs.append(sim)
        sim.start()
        config = write_daemon_config(folder, sim.robot_port, frames_dir=sim.frames_dir,
                                     one_process=False)  # the product as configured
        daemon = DaemonProc(folder, config)
        procs.append(daemon)
        daemon.start()
        cell = CrossCell(folder, sim, daemon, true_tcp_mm(FEEDER_SCENE))
        yield cell
        procs.append(cell.daemon)  # a test may have replaced it (kill -9 and restart)
    finally:
        for proc in reversed(procs):
            proc.stop()
