"""Render the embedded simulated cell's camera frames in worker processes.

The renderer stands in for the cameras' own hardware. Run in the daemon's process (threads at
nice +10) it still competed with the event loop for the interpreter and the CPU: ~0.1-0.3 s of
numpy/OpenCV per frame, with the GIL taken between the C calls, and the PLC's p99 round trip
during calibrations was ~7 ms against a 5 ms target. Real cameras are separate devices; so are
these: one worker process per view (spawned, not forked: the daemon has threads and an event
loop), at a lower priority (nice +10), each holding its own renderer state (the noise-free
render cache and that view's noise generator, seeded as in the daemon's process, so a view's
frames are the same sequence as with in-process rendering).

A frame is rendered from what the caller sends (view, image faults, the true joints at the
exposure, the grab number and simulated time) and comes back through the process pool's pipe
(a 2448 x 2048 frame: 5 MB, a few ms). This module knows processes, not the cell: the caller
(:meth:`pivotd.drivers.sim.world.SimCell.start_render_workers`) passes the two module-level
functions each process runs, one building its renderer from the scene and one rendering a
frame with it. The workers are started when the cell is built (a warm-up task per
view, so the first grab does not wait for a Python start-up and the imports) and stopped with
the cell; if a worker dies, the next render raises CameraConnectionLost naming the view.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from pivotd.errors import CameraConnectionLost
from pivotd.processes import spawn_pool, started_pid

log = logging.getLogger("pivotd.sim.render")

#: nice increment of the render processes (they stand in for the cameras' own hardware)
RENDER_NICE_INCREMENT = 10

class RenderWorkers:
    """One render process per view of ``scene`` (see the module docstring)."""

    def __init__(self, scene: Any, init: Callable[[Any], None], render: Callable[..., Any],
                 views: tuple[str, ...] = ("x", "y"),
                 nice: int = RENDER_NICE_INCREMENT) -> None:
        """``init(scene)`` runs once in each process; ``render(view, faults, joints, noise,
        grab_number, time_s)`` renders one frame there. Both must be module-level functions
        (they are pickled by name into the spawned processes)."""
        self._render_fn = render
        # spawned, at nice +``nice``, exiting with the daemon (pivotd.processes)
        self._pools: dict[str, ProcessPoolExecutor] = {
            view: spawn_pool(1, init, (scene,), nice) for view in views}
        # start the processes now (spawn + imports take ~1 s): by the first grab they are up
        self._warm: dict[str, Future[int]] = {
            view: pool.submit(started_pid) for view, pool in self._pools.items()}

    def pids(self, timeout_s: float = 60.0) -> dict[str, int]:
        """The render processes' ids (waits for their start-up)."""
        return {view: f.result(timeout_s) for view, f in self._warm.items()}

    async def render(self, view: str, faults: tuple[Any, ...], joints: Any, *,
                     noise: bool = True, grab_number: int = 0, time_s: float = 0.0) -> Any:
        """The CellFrame of ``view`` rendered in its process."""
        pool = self._pools.get(view)
        if pool is None:
            raise CameraConnectionLost(f"camera view {view!r}: render workers stopped")
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(pool, self._render_fn, view, tuple(faults), joints,
                                              noise, grab_number, time_s)
        except BrokenProcessPool as exc:
            raise CameraConnectionLost(
                f"camera view {view!r}: the simulated camera's render process died") from exc

    def stop(self) -> None:
        """Stop the render processes (idempotent; does not wait for a render in progress)."""
        pools, self._pools = self._pools, {}
        for pool in pools.values():
            pool.shutdown(wait=False, cancel_futures=True)
