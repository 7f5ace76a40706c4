"""FrameFeeder: atomic writes outside the camera folder, feed_once and the asyncio loop."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from camera_support import rendered_frame

from pivotd.drivers.sim.feeder import FrameFeeder


def test_feed_once_writes_each_camera_lossless(tmp_path: Path) -> None:
    frames = {"x": rendered_frame(1), "y": rendered_frame(2)}
    feeder = FrameFeeder(lambda: frames, {"x": tmp_path / "x", "y": tmp_path / "y"})
    written = feeder.feed_once()
    assert written == {"x": tmp_path / "x" / "frame.bmp", "y": tmp_path / "y" / "frame.bmp"}
    for name, path in written.items():
        np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), frames[name])
        assert sorted(p.name for p in path.parent.iterdir()) == ["frame.bmp"]  # nothing else
    assert feeder.frames_written == 2


def test_frames_are_readable_by_other_users_as_the_umask_allows(tmp_path: Path) -> None:
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    feeder = FrameFeeder(lambda: {"x": rendered_frame(1)}, {"x": tmp_path / "x"})
    path = feeder.feed_once()["x"]
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_temp_files_live_outside_the_folder(tmp_path: Path) -> None:
    feeder = FrameFeeder(lambda: {}, {"x": tmp_path / "cams" / "x"})
    tmp = feeder.tmp_dir_for("x")
    assert tmp.parent == tmp_path / "cams" and tmp != tmp_path / "cams" / "x"
    with pytest.raises(ValueError, match="inside the camera folder"):
        FrameFeeder(lambda: {}, {"x": tmp_path / "x"}, tmp_dir=tmp_path / "x" / "tmp")


def test_reader_never_sees_a_partial_file(tmp_path: Path) -> None:
    # A reader polls the file while the feeder replaces it 60 times: every read must decode to
    # one of the two complete images (a non-atomic write would give truncated files).
    images = [rendered_frame(0, 640, 480), rendered_frame(9, 640, 480)]
    feeder = FrameFeeder(lambda: {}, {"x": tmp_path / "x"})
    feeder.write("x", images[0])
    stop = threading.Event()
    bad: list[str] = []
    reads = [0]

    def reader() -> None:
        path = feeder.path_for("x")
        while not stop.is_set():
            data = np.fromfile(path, dtype=np.uint8)
            image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
            reads[0] += 1
            if image is None or not any(np.array_equal(image, im) for im in images):
                bad.append(f"read {reads[0]}: {len(data)} bytes")

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for i in range(60):
            feeder.write("x", images[i % 2])
    finally:
        stop.set()
        thread.join()
    assert reads[0] > 5
    assert bad == []
    assert list(feeder.tmp_dir_for("x").iterdir()) == []  # no temp file left behind


@pytest.mark.parametrize("filename", ["frame.png", "frame.tif"])
def test_png_and_tiff_are_lossless_too(tmp_path: Path, filename: str) -> None:
    image = rendered_frame(5)
    feeder = FrameFeeder(lambda: {"x": image}, {"x": tmp_path / "x"}, filename=filename)
    (path,) = feeder.feed_once().values()
    assert path.name == filename
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), image)
    with pytest.raises(ValueError, match="lossless"):
        FrameFeeder(lambda: {}, {"x": tmp_path / "x"}, filename="frame.jpg")


def test_rejects_non_mono8_images_and_unknown_cameras(tmp_path: Path) -> None:
    feeder = FrameFeeder(lambda: {}, {"x": tmp_path / "x"})
    with pytest.raises(ValueError, match="uint8 HxW"):
        feeder.write("x", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8 HxW"):
        feeder.write("x", np.zeros((4, 4), np.uint16))
    with pytest.raises(KeyError, match="no folder for camera 'z'"):
        feeder.write("z", np.zeros((4, 4), np.uint8))


def test_async_loop_feeds_the_current_frame_until_stopped(tmp_path: Path) -> None:
    counter = [0]

    def source() -> dict[str, np.ndarray]:
        counter[0] += 1
        return {"x": rendered_frame(counter[0])}

    feeder = FrameFeeder(source, {"x": tmp_path / "x"})

    async def scenario() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(feeder.run(interval_s=0.01, stop=stop))
        await asyncio.sleep(0.2)
        stop.set()
        await asyncio.wait_for(task, timeout=1.0)

    asyncio.run(scenario())
    assert feeder.frames_written == counter[0] >= 3
    last = cv2.imread(str(feeder.path_for("x")), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(last, rendered_frame(counter[0]))
