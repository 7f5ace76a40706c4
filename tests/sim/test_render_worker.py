"""The embedded cell's render worker processes (drivers/sim/render_worker.py): the
frames are those of in-process rendering, bit for bit, from other processes; stop ends them."""

from __future__ import annotations

import asyncio
import os
import time

import numpy as np

from pivotd.drivers.sim.camera import SimCamera
from pivotd.drivers.sim.scene import scene_from_mapping
from pivotd.drivers.sim.world import SimCell
from tests.orphans import alive, workers_outliving_a_killed_owner

SMALL = {"width_px": 320, "height_px": 240, "ppmm": 40.0}
SCENE = {"cameras": {"x": SMALL, "y": SMALL}, "time_scale": 50.0,
         "camera_faults": [{"kind": "frozen", "from_grab": 3}]}


async def _grab(cell: SimCell, count: int) -> list[tuple[np.ndarray, int | None]]:
    cams = [SimCamera(v, cell, v) for v in "xy"]
    out = []
    for cam in cams:
        await cam.open()
    for _ in range(count):
        for cam in cams:
            frame = await cam.grab(timeout_s=5.0)
            out.append((frame.image, frame.frame_id))
    return out


def test_worker_frames_equal_in_process_frames_and_stop_ends_the_processes() -> None:
    scene = scene_from_mapping(SCENE)
    local = SimCell.from_scene(scene)
    remote = SimCell.from_scene(scene)
    remote.start_render_workers()
    pids = remote.render_workers.pids()
    assert set(pids) == {"x", "y"} and os.getpid() not in pids.values()

    async def both() -> tuple[list, list]:
        try:
            return await _grab(local, 4), await _grab(remote, 4)
        finally:
            await local.stop()
            await remote.stop()

    mine, theirs = asyncio.run(both())
    assert len(mine) == len(theirs) == 8
    for (a, ia), (b, ib) in zip(mine, theirs, strict=True):
        assert ia == ib
        np.testing.assert_array_equal(a, b)
    # the frozen fault applies to worker frames too: from grab 3 on, grab 2's image again
    for view in range(2):
        frozen = [theirs[2 * k + view][0] for k in range(1, 4)]
        assert all(np.array_equal(frozen[0], f) for f in frozen)
        assert not np.array_equal(theirs[view][0], frozen[0])  # fresh noise before the fault
    assert remote.render_workers is None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.1)
    assert not any(alive(p) for p in pids.values())


_ORPHAN_SCRIPT = """
import sys, time
from pivotd.drivers.sim.scene import scene_from_mapping
from pivotd.drivers.sim.world import SimCell
cell = SimCell.from_scene(scene_from_mapping({scene!r}))
cell.start_render_workers()
workers = cell.render_workers
print(" ".join(str(p) for p in workers.pids().values()), flush=True)
time.sleep(600)
"""


def test_render_processes_end_when_the_daemon_is_killed() -> None:
    """kill -9 of the process that owns the workers (a daemon killed mid-job) must not leave
    render processes behind: they notice they were re-parented and exit."""
    assert workers_outliving_a_killed_owner(_ORPHAN_SCRIPT.format(scene=SCENE), 2) == []
