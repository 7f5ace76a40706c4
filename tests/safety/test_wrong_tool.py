"""No move trusts the tool number: the PLC starts a job for the wrong tool of the table.

Tools 1 (TCP z 120 mm) and 2 (60 mm) in the table, tool 1 mounted, the PLC starts job 1 with
TOOL_ID 2. Without the tool check the approach would put the flange where tool 2's tip is at
the reference point: tool 1's real tip 60 mm lower, 30 mm below the cell floor. With it the
approach stops at the standoff (tool 1's tip at the reference point), looks, sees a tip there
and fails with 511; nothing moves below the standoff, nothing moves after the look."""

from __future__ import annotations

import dataclasses
import time

import pytest

from pivotd.daemon.packml import State
from pivotd.errors import ToolMismatch
from pivotd.procedure.tool_table import ToolGeometry
from tests.safety.harness import Harness

TABLE = (ToolGeometry(1, (0.0, 0.0, -120.0), 0.5), ToolGeometry(2, (0.0, 0.0, -60.0), 0.5))


def _run(mounted: int, named: int, job: int = 1) -> Harness:
    h = Harness(7, table=TABLE, mounted=mounted)
    # the fuzz's cameras deliver the same blank frame at every pose: no image-follows-the-
    # motion check here (the measurer reports the true pivot)
    h.config = dataclasses.replace(h.config, motion_check=dataclasses.replace(
        h.config.motion_check, enabled=False))
    assert h.start_job(job, named)
    deadline = time.monotonic() + 60.0
    while h.state not in (State.ABORTED, State.STOPPED, State.COMPLETE):
        assert time.monotonic() < deadline, f"still {h.state.name}"
        h.wait(5)
        time.sleep(0.001)  # the job's store probe runs on an executor thread (real time)
    return h


@pytest.mark.parametrize("job", [1, 2, 3, 4])
def test_a_job_for_the_shorter_tool_stops_at_the_standoff_with_511(job: int) -> None:
    h = _run(mounted=1, named=2, job=job)
    try:
        assert h.state == State.ABORTED
        assert h.core.error_code == ToolMismatch.code == 511
        counts = h.check()  # the oracle: 0 unsafe; no pivot below the standoff
        assert counts["unsafe"] == 0 and counts["below_standoff"] == 0
        log = h.cell.controller.move_log
        lowest = min(h.lowest_pivot_z(r) for r in log)
        # the standoff: the mounted tool's tip at the reference point (z 0), never lower;
        # without the check it would have gone to z -60
        assert lowest == pytest.approx(0.0, abs=0.2)
        # the last move ended at the standoff: nothing moved after the look
        assert h.lowest_pivot_z(log[-1]) == pytest.approx(0.0, abs=0.2)
        assert not h.cell.controller.snapshot().moving
        message = h.core.image  # the PLC sees the code; the history records the message
        del message
        record = h.store.last_results()[2]
        assert record["code"] == 511
        assert ("the mounted tool is not tool 2" in record["message"]
                and "60.0 mm lower than tool 2's TCP predicts" in record["message"]
                and "is tool 1 mounted?" in record["message"]), record["message"]
    finally:
        h.close()


def test_the_right_tool_of_the_table_calibrates_through_the_stops() -> None:
    # tool 2 named and mounted: the approach stops at the standoff for tool 1 (flange 60 mm
    # higher), sees an empty view, rules tool 1 out, descends and confirms tool 2
    h = _run(mounted=2, named=2)
    try:
        assert h.state == State.COMPLETE, h.core.error_code
        assert h.check()["unsafe"] == 0
        ends: list[float] = []
        for r in h.cell.controller.move_log:  # flange z at each move's end, repeats merged
            z = round(float(r.planned_end[2]), 1)
            if not ends or ends[-1] != z:
                ends.append(z)
        # pre-pose 10 mm above the standoff, the standoff (flange z 120: tool 1's tip would
        # be at the reference point), then the first pose (flange z 60)
        assert ends[:3] == [130.0, 120.0, 60.0], ends
    finally:
        h.close()


def test_the_longer_tool_named_and_mounted_needs_no_stop() -> None:
    h = _run(mounted=1, named=1)
    try:
        assert h.state == State.COMPLETE, h.core.error_code
    finally:
        h.close()


def test_a_shorter_tool_mounted_than_named_fails_at_the_first_pose_without_harm() -> None:
    # tool 1 named, tool 2 mounted: the real tip is 60 mm above where tool 1's TCP puts it,
    # out of view: the vision's 401 at the first pose (the tip higher than expected is no
    # danger), with the hint
    h = _run(mounted=2, named=1)
    try:
        assert h.state == State.ABORTED
        assert h.core.error_code == 401
        assert h.check()["unsafe"] == 0
    finally:
        h.close()
