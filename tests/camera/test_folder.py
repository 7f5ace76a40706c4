"""Folder camera: newest image, replay list, incomplete files, bad images, settings errors."""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from camera_support import HEIGHT, WIDTH, rendered_frame, run

from pivotd.drivers.camera.folder import FolderCamera
from pivotd.errors import BadFrame, CameraError, CameraTimeout, ConfigError
from pivotd.registry import DriverContext, create_driver


def make(settings: dict, name: str = "x", config_dir: Path | None = None) -> FolderCamera:
    extra = {"config_dir": str(config_dir)} if config_dir else {}
    ctx = DriverContext(key_path=f"cameras.{name}", extra=extra)
    return create_driver("camera", name, {"driver": "folder", **settings}, ctx)


def write_png(path: Path, image: np.ndarray, mtime: float | None = None) -> None:
    assert cv2.imwrite(str(path), image)
    if mtime is not None:
        os.utime(path, (mtime, mtime))


async def grab_images(camera: FolderCamera, count: int, timeout_s: float = 1.0) -> list:
    await camera.open()
    try:
        return [await camera.grab(timeout_s=timeout_s) for _ in range(count)]
    finally:
        await camera.close()


def test_newest_image_by_modification_time(tmp_path: Path) -> None:
    old = time.time() - 100
    write_png(tmp_path / "b.png", rendered_frame(1), old)
    write_png(tmp_path / "a.png", rendered_frame(2), old + 10)  # newer despite the name
    (frame,) = run(grab_images(make({"folder": str(tmp_path)}), 1))
    np.testing.assert_array_equal(frame.image, rendered_frame(2))


def test_file_younger_than_settle_time_is_skipped(tmp_path: Path) -> None:
    write_png(tmp_path / "old.png", rendered_frame(1), time.time() - 10)
    write_png(tmp_path / "new.png", rendered_frame(2))  # just written: may be incomplete
    (frame,) = run(grab_images(make({"folder": str(tmp_path), "settle_s": 5.0}), 1))
    np.testing.assert_array_equal(frame.image, rendered_frame(1))


def test_truncated_young_file_is_skipped_old_one_is_bad_frame(tmp_path: Path) -> None:
    write_png(tmp_path / "good.png", rendered_frame(1), time.time() - 10)
    data = cv2.imencode(".png", rendered_frame(2))[1].tobytes()
    (tmp_path / "half.png").write_bytes(data[: len(data) // 2])  # a writer still at work
    (frame,) = run(grab_images(make({"folder": str(tmp_path), "settle_s": 0.0}), 1))
    np.testing.assert_array_equal(frame.image, rendered_frame(1))
    os.utime(tmp_path / "half.png", (time.time() - 5, time.time() - 5))  # never completed
    with pytest.raises(BadFrame, match="half.png: not a readable image"):
        run(grab_images(make({"folder": str(tmp_path), "settle_s": 0.0}), 1))


def test_only_after_grab_never_returns_a_frame_older_than_the_grab(tmp_path: Path) -> None:
    import threading

    write_png(tmp_path / "old.png", rendered_frame(1), time.time() - 0.05)
    camera = make({"folder": str(tmp_path), "settle_s": 0.0, "only_after_grab": True})

    async def scenario() -> None:
        await camera.open()
        try:
            with pytest.raises(CameraTimeout, match="no image written after the grab began"):
                await camera.grab(timeout_s=0.2)
            # a frame written while the grab waits is the one it returns
            writer = threading.Timer(0.1, write_png, (tmp_path / "new.png", rendered_frame(2)))
            writer.start()
            frame = await camera.grab(timeout_s=2.0)
            writer.join()
            np.testing.assert_array_equal(frame.image, rendered_frame(2))
        finally:
            await camera.close()

    run(scenario())


def test_wait_for_new_times_out_without_a_new_image(tmp_path: Path) -> None:
    write_png(tmp_path / "a.png", rendered_frame(1), time.time() - 10)
    camera = make({"folder": str(tmp_path), "settle_s": 0.0, "wait_for_new": True})

    async def scenario() -> None:
        await camera.open()
        try:
            await camera.grab(timeout_s=0.5)
            start = time.monotonic()
            with pytest.raises(CameraTimeout, match="no new image"):
                await camera.grab(timeout_s=0.2)
            assert time.monotonic() - start < 0.4
            write_png(tmp_path / "b.png", rendered_frame(2))
            frame = await camera.grab(timeout_s=0.5)
            np.testing.assert_array_equal(frame.image, rendered_frame(2))
        finally:
            await camera.close()

    run(scenario())


def test_replay_in_order_then_clear_error(tmp_path: Path) -> None:
    names = []
    for i in range(3):
        write_png(tmp_path / f"pose{i}.png", rendered_frame(i))
        names.append(f"pose{i}.png")
    camera = make({"files": names}, config_dir=tmp_path)  # relative to the config's folder

    async def scenario() -> list:
        await camera.open()
        try:
            frames = [await camera.grab() for _ in range(3)]
            with pytest.raises(CameraError, match="replay finished after 3 files"):
                await camera.grab()
            return frames
        finally:
            await camera.close()

    frames = run(scenario())
    for i, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.image, rendered_frame(i))
    assert [f.sequence for f in frames] == [1, 2, 3]


def test_replay_loop_starts_again(tmp_path: Path) -> None:
    for i in range(2):
        write_png(tmp_path / f"p{i}.png", rendered_frame(i))
    files = [str(tmp_path / "p0.png"), str(tmp_path / "p1.png")]
    frames = run(grab_images(make({"files": files, "loop": True}), 5))
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.image, rendered_frame(k % 2))


def test_colour_and_16_bit_images_become_mono8(tmp_path: Path) -> None:
    grey = rendered_frame(4)
    write_png(tmp_path / "c.png", cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    write_png(tmp_path / "w.png", grey.astype(np.uint16) * 257)  # 16-bit full scale
    files = [str(tmp_path / "c.png"), str(tmp_path / "w.png")]
    colour, wide = run(grab_images(make({"files": files}), 2))
    np.testing.assert_array_equal(colour.image, grey)
    np.testing.assert_array_equal(wide.image, grey)


def test_wrong_size_is_bad_frame_naming_the_file(tmp_path: Path) -> None:
    write_png(tmp_path / "ok.png", rendered_frame(0))
    write_png(tmp_path / "small.png", rendered_frame(1, width=160, height=120))
    files = [str(tmp_path / "ok.png"), str(tmp_path / "small.png")]

    async def scenario(settings: dict) -> None:
        camera = make(settings)
        await camera.open()
        try:
            await camera.grab()
            with pytest.raises(BadFrame, match=r"small.png: image is 160x120 px, .* 320x240"):
                await camera.grab()
        finally:
            await camera.close()

    run(scenario({"files": files}))  # expected size from the first frame
    run(scenario({"files": files, "width": WIDTH, "height": HEIGHT}))


def test_unreadable_file_is_bad_frame(tmp_path: Path) -> None:
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(BadFrame, match="junk.png: not a readable image"):
        run(grab_images(make({"files": [str(tmp_path / "junk.png")]}), 1))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"folder": "a", "colour": True}, r"cameras\.x\.colour: unknown key"),
        ({}, "exactly one of 'folder' or 'files'"),
        ({"folder": "a", "files": ["b.png"]}, "exactly one of 'folder' or 'files'"),
        ({"files": []}, "replay list is empty"),
        ({"folder": "a", "settle_s": -1},
         r"cameras\.x\.settle_s: -1.0 s is below the minimum 0.0 s"),
    ],
)
def test_settings_errors_name_the_key(settings: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make(settings)


def test_missing_folder_or_file_is_reported_on_open(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        run(make({"folder": str(tmp_path / "nowhere")}).open())
    with pytest.raises(ConfigError, match="replay file .*gone.png does not exist"):
        run(make({"files": [str(tmp_path / "gone.png")]}).open())
