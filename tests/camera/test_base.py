"""The threaded camera base (drivers/camera/base.py): the freshness rule as a pure
function, and the shell around a scripted backend (stale frames dropped, StaleFrame 306,
the trigger only after not_before)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from pivotd.drivers.camera.base import RawFrame, ThreadedCamera, stale_reason
from pivotd.errors import CameraError, StaleFrame

IMAGE = np.zeros((4, 4), np.uint8)


def test_stale_reason_rules() -> None:
    now = time.monotonic()
    fresh = RawFrame(IMAGE, triggered_s=now)
    assert stale_reason(fresh, now, None) is None
    # 2. a frame counter that does not increase: a repeat
    assert "frame id 5" in stale_reason(RawFrame(IMAGE, now, frame_id=5), now, 5)
    assert stale_reason(RawFrame(IMAGE, now, frame_id=6), now, 5) is None
    # 3. a device timestamp before the time latched before the trigger
    early = RawFrame(IMAGE, now, device_time=999, device_time_floor=1000)
    assert "before the trigger" in stale_reason(early, now, None)
    assert stale_reason(RawFrame(IMAGE, now, device_time=1001, device_time_floor=1000),
                        now, None) is None
    # 4. an image (file) older than not_before; within the clock-conversion slack is fine
    assert "older" in stale_reason(RawFrame(IMAGE, now, origin_s=now - 0.5), now, None)
    assert stale_reason(RawFrame(IMAGE, now, origin_s=now - 0.0005), now, None) is None
    # without not_before only the device rules apply
    assert stale_reason(RawFrame(IMAGE, now, origin_s=now - 9), None, None) is None
    assert stale_reason(RawFrame(IMAGE, now, frame_id=3), None, 3) is not None


class Scripted(ThreadedCamera):
    """Delivers the frame ids of ``script`` in order (None: no counter)."""

    def __init__(self, script: list[int | None], stale_origin: bool = False) -> None:
        super().__init__("s", grab_timeout_s=0.3)
        self.script = list(script)
        self.stale_origin = stale_origin
        self.calls: list[tuple[float, float | None]] = []

    def _open_blocking(self) -> None:
        pass

    def _close_blocking(self) -> None:
        pass

    def _grab_blocking(self, deadline: float, not_before: float | None) -> RawFrame:
        self.calls.append((time.monotonic(), not_before))
        frame_id = self.script.pop(0) if self.script else 1
        origin = (not_before - 1.0) if (self.stale_origin and not_before) else None
        time.sleep(0.01)
        return RawFrame(np.full((4, 4), frame_id or 0, np.uint8), time.monotonic(),
                        frame_id=frame_id, origin_s=origin)


def test_repeated_frame_ids_are_dropped_and_counted() -> None:
    async def scenario() -> tuple[list, Scripted]:
        cam = Scripted([1, 1, 1, 2, 3])
        await cam.open()
        frames = [await cam.grab(), await cam.grab(), await cam.grab()]
        await cam.close()
        return frames, cam

    frames, cam = asyncio.run(scenario())
    assert [f.frame_id for f in frames] == [1, 2, 3]
    assert [f.sequence for f in frames] == [1, 2, 3]
    assert cam.stale_frames_dropped == 2


def test_only_stale_frames_end_in_306_within_the_timeout() -> None:
    async def scenario() -> tuple[float, StaleFrame]:
        cam = Scripted([], stale_origin=True)
        await cam.open()
        started = time.monotonic()
        with pytest.raises(StaleFrame) as info:
            await cam.grab(timeout_s=0.3, not_before=time.monotonic())
        elapsed = time.monotonic() - started
        await cam.close()
        return elapsed, info.value

    elapsed, exc = asyncio.run(scenario())
    assert exc.code == 306 and exc.details["stale_frames"] >= 2
    assert 0.3 <= elapsed <= 0.6


def test_the_backend_is_called_only_after_not_before() -> None:
    async def scenario() -> tuple[Scripted, float]:
        cam = Scripted([1])
        await cam.open()
        not_before = time.monotonic() + 0.25
        frame = await cam.grab(timeout_s=0.2, not_before=not_before)  # the wait is not a timeout
        await cam.close()
        assert frame.not_before == not_before
        return cam, not_before

    cam, not_before = asyncio.run(scenario())
    assert cam.calls[0][0] >= not_before and cam.calls[0][1] == not_before


def test_grab_before_open_and_after_close_raise() -> None:
    async def scenario() -> None:
        cam = Scripted([1])
        with pytest.raises(CameraError):
            await cam.grab()
        await cam.open()
        await cam.close()
        await cam.close()
        with pytest.raises(CameraError):
            await cam.grab()

    asyncio.run(scenario())
