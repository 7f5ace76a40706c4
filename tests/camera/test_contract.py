"""The Camera contract, run against every backend of conftest.BACKENDS."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from camera_support import Backend, rendered_frame, run

from pivotd.errors import CameraError, CameraTimeout, StaleFrame
from pivotd.protocols import Camera, Frame


def test_frames_are_mono8_with_increasing_sequence_and_time(backend: Backend) -> None:
    async def scenario() -> list[Frame]:
        camera = backend.make("x")
        assert isinstance(camera, Camera)
        assert camera.name == "x"
        await camera.open()
        try:
            return [await camera.grab(timeout_s=2.0) for _ in range(3)]
        finally:
            await camera.close()

    frames = run(scenario())
    for frame in frames:
        assert isinstance(frame, Frame)
        assert frame.camera == "x"
        assert frame.image.dtype == np.uint8
        assert frame.image.shape == backend.shape
        assert math.isfinite(frame.exposure_us) and frame.exposure_us >= 0.0
    sequences = [f.sequence for f in frames]
    stamps = [f.timestamp for f in frames]
    assert all(b > a for a, b in zip(sequences, sequences[1:], strict=False)), sequences
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), stamps


def test_grab_shows_the_fed_image(fed_backend: Backend) -> None:
    backend = fed_backend
    assert backend.feed is not None

    async def scenario() -> list[np.ndarray]:
        camera = backend.make("y")
        await camera.open()
        try:
            grabbed = []
            for i in (3, 7):
                backend.feed("y", rendered_frame(i))
                grabbed.append((await camera.grab(timeout_s=2.0)).image)
            return grabbed
        finally:
            await camera.close()

    first, second = run(scenario())
    np.testing.assert_array_equal(first, rendered_frame(3))
    np.testing.assert_array_equal(second, rendered_frame(7))


def test_close_twice_and_grab_after_close_raises(backend: Backend) -> None:
    async def scenario() -> None:
        camera = backend.make("x")
        await camera.open()
        await camera.grab(timeout_s=2.0)
        await camera.close()
        await camera.close()
        with pytest.raises(CameraError):
            await camera.grab(timeout_s=0.5)

    run(scenario())


def test_close_without_open_is_fine(backend: Backend) -> None:
    async def scenario() -> None:
        camera = backend.make("x")
        await camera.close()
        with pytest.raises(CameraError):
            await camera.grab(timeout_s=0.5)

    run(scenario())


def test_timeout_raises_camera_timeout_within_the_timeout(backend: Backend) -> None:
    timeout_s = 0.3

    async def scenario() -> float:
        camera = backend.make("x", stalled=True)
        await camera.open()
        try:
            start = time.monotonic()
            with pytest.raises(CameraTimeout):
                await camera.grab(timeout_s=timeout_s)
            return time.monotonic() - start
        finally:
            await camera.close()

    elapsed = run(scenario())
    # Slack for a loaded 2-core CI machine; a driver ignoring the timeout takes >= 0.7 s here.
    assert timeout_s * 0.9 <= elapsed <= timeout_s + 0.35, elapsed


# --- fresh frames: not_before, frame ids ------------------------------------------
def _fresh_overrides(backend: Backend) -> dict:
    # the folder camera judges a file's age only with only_after_grab (a folder of fixed test
    # images has none); the other backends always do
    return {"only_after_grab": True} if backend.driver == "folder" else {}


def test_grab_triggers_after_not_before_and_says_so(backend: Backend) -> None:
    async def scenario() -> list[tuple[Frame, float, float]]:
        camera = backend.make("x", **_fresh_overrides(backend))
        await camera.open()
        loop = asyncio.get_running_loop()
        try:
            out = []
            for i in range(2):
                not_before = time.monotonic() + 0.2
                if backend.feed is not None:  # the scene after not_before
                    loop.call_later(0.25, backend.feed, "x", rendered_frame(10 + i))
                frame = await camera.grab(timeout_s=2.0, not_before=not_before)
                out.append((frame, not_before, time.monotonic()))
            return out
        finally:
            await camera.close()

    results = run(scenario())
    for i, (frame, not_before, returned) in enumerate(results):
        assert frame.not_before == not_before
        assert returned >= not_before
        if backend.feed is not None:
            np.testing.assert_array_equal(frame.image, rendered_frame(10 + i))
    ids = [frame.frame_id for frame, _, _ in results]
    assert all(i is None for i in ids) or all(b > a for a, b in zip(ids, ids[1:], strict=False))


def test_a_frame_from_before_not_before_is_never_returned(fed_backend: Backend) -> None:
    backend = fed_backend
    assert backend.feed is not None

    async def scenario() -> np.ndarray:
        camera = backend.make("y", **_fresh_overrides(backend))
        await camera.open()
        try:
            backend.feed("y", rendered_frame(4))  # the robot before the move
            await asyncio.sleep(0.05)
            not_before = time.monotonic()  # the robot reports in position
            asyncio.get_running_loop().call_later(0.3, backend.feed, "y", rendered_frame(9))
            return (await camera.grab(timeout_s=2.0, not_before=not_before)).image
        finally:
            await camera.close()

    np.testing.assert_array_equal(run(scenario()), rendered_frame(9))


def test_only_frames_from_before_not_before_time_out_as_stale_or_timeout(
        fed_backend: Backend) -> None:
    backend = fed_backend
    assert backend.feed is not None

    async def scenario() -> None:
        camera = backend.make("x", **_fresh_overrides(backend))
        await camera.open()
        try:
            backend.feed("x", rendered_frame(2))
            await asyncio.sleep(0.05)
            with pytest.raises((CameraTimeout, StaleFrame)):
                await camera.grab(timeout_s=0.4, not_before=time.monotonic())
        finally:
            await camera.close()

    run(scenario())


def test_a_window_is_delivered_as_set_or_refused(backend: Backend) -> None:
    """A WindowedCamera either delivers the window it returns (never narrower than asked,
    within the frame, frames of its size marked with it) or refuses it (None) and goes on
    delivering whole frames; the whole frame comes back with set_window(None)."""
    from pivotd.protocols import WindowedCamera

    async def scenario() -> tuple:
        camera = backend.make("x")
        await camera.open()
        try:
            h, w = backend.shape
            asked = (w // 4 + 1, h // 4 + 1, w // 3, h // 3)
            windowed = isinstance(camera, WindowedCamera)  # else: refuses by not asking
            got = await camera.set_window(asked) if windowed else None
            part = await camera.grab(timeout_s=2.0)
            if windowed:
                await camera.set_window(None)
            whole = await camera.grab(timeout_s=2.0)
            return asked, got, part, whole
        finally:
            await camera.close()

    asked, got, part, whole = run(scenario())
    h, w = backend.shape
    if got is None:
        assert part.window is None and part.image.shape == backend.shape
    else:
        x0, y0, gw, gh = got
        ax, ay, aw, ah = asked
        assert x0 <= ax and y0 <= ay and x0 + gw >= ax + aw and y0 + gh >= ay + ah
        assert 0 <= x0 and 0 <= y0 and x0 + gw <= w and y0 + gh <= h
        assert part.window == got and part.image.shape == (gh, gw)
    assert whole.window is None and whole.image.shape == backend.shape
