"""The job interface between the calibration procedure and the daemon.

A job runs in PackML's Execute state. The daemon builds it with the drivers, the tool and the
config, awaits :meth:`Job.run`, and cancels the task to stop or abort it: a job must stop the
robot (``await robot.stop()``) when cancelled and re-raise ``asyncio.CancelledError``. Progress
goes through the callback; the result or a typed :class:`pivotd.errors.PivotdError` (whose
``code`` is the documented error code) ends the job. The job table (PLC job number -> class,
and the names derived from it) is :mod:`pivotd.procedure.jobs`, which builds on this module.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol


@dataclass(frozen=True)
class Progress:
    """A progress report: pose k of K (1-based), the servo iteration, the residual in mm."""

    job: str
    percent: int
    pose_index: int
    pose_count: int
    iteration: int = 0
    residual_mm: tuple[float, float, float] | None = None
    message: str = ""


ProgressCallback = Callable[[Progress], None]


@dataclass(frozen=True)
class JobResult:
    """What a finished job reports.

    ``tcp_mm`` (flange -> pivot) and ``pivot_mm`` (pivot in base) are set by jobs that measure
    them; ``rms_mm`` and ``max_mm`` are per-pose 3-D distances; ``details`` is the JSON-ready
    record written to the history (every pose, its winning method and every method's fit).
    """

    job: str
    tool_id: int
    tcp_mm: tuple[float, float, float] | None = None
    pivot_mm: tuple[float, float, float] | None = None
    rms_mm: float | None = None
    max_mm: float | None = None
    poses_used: int = 0
    image_pairs: int = 0
    robot_moves: int = 0
    details: dict[str, Any] = field(default_factory=dict)
    # camera-to-robot job: the fitted transform, for the daemon to store atomically
    camera_to_robot: Any = None
    # images and overlays for the report folder: name -> uint8 image (greyscale or BGR)
    report_images: dict[str, Any] = field(default_factory=dict)
    # the TCP's uncertainty (pivotd/calibration/uncertainty.py): 1 sigma per flange axis and
    # the 95 % bound on the 3-D error, mm; None when the job does not measure a TCP
    tcp_sigma_mm: tuple[float, float, float] | None = None
    tcp_u95_mm: float | None = None
    # the tool-health figures (pivotd/calibration/tool_health.py ToolHealth) and their
    # verdict against the tool table's limits (pivotd/calibration/tool_limits.py); None when
    # the job does not measure them
    health: Any = None
    health_verdict: Any = None


class Job(Protocol):
    name: str

    async def run(self, progress: ProgressCallback) -> JobResult:
        """Run to the end; raise a PivotdError with its code on failure."""
