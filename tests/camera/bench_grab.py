"""Grab-time figures of docs/cameras.md: `.venv/bin/python tests/camera/bench_grab.py`.

Not a test (pytest does not collect it). Sets PYLON_CAMEMU=1 for itself. Prints the median and
maximum host-side time of 10 grabs after one warm-up grab for each setup.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run from anywhere
os.environ["PYLON_CAMEMU"] = "1"

from pivotd.drivers.sim.feeder import FrameFeeder  # noqa: E402
from pivotd.registry import DriverContext, create_driver  # noqa: E402

GRABS = 10


def summary(seconds: list[float]) -> str:
    ordered = sorted(seconds)
    return f"median {statistics.median(ordered) * 1e3:.1f} ms, max {ordered[-1] * 1e3:.1f} ms"


async def grab_times(driver: str, settings: dict[str, Any]) -> tuple[tuple[int, ...], str]:
    camera = create_driver("camera", "x", {"driver": driver, **settings},
                           DriverContext(key_path="cameras.x"))
    await camera.open()
    times = []
    try:
        frame = await camera.grab()
        for _ in range(GRABS):
            start = time.perf_counter()
            frame = await camera.grab()
            times.append(time.perf_counter() - start)
    finally:
        await camera.close()
    return frame.image.shape, summary(times)


def main() -> None:
    rng = np.random.default_rng(0)
    image = np.full((2048, 2448), 225.0)
    image[900:1100, 1000:1400] = 20.0
    image = np.clip(image + rng.normal(0.0, 2.0, image.shape), 0, 255).astype(np.uint8)
    folder = Path(tempfile.mkdtemp(prefix="pivotd-bench-")) / "x"
    feeder = FrameFeeder(lambda: {"x": image}, {"x": folder})
    writes = []
    for _ in range(GRABS):
        start = time.perf_counter()
        feeder.feed_once()
        writes.append(time.perf_counter() - start)
    print(f"feeder write (BMP) 2448x2048: {summary(writes)}")
    full = {"width": 2448, "height": 2048}
    setups = [
        ("basler emulator image folder", "basler",
         {"emulator_image_folder": str(folder), "roi": full}),
        ("basler emulator test image, continuous", "basler",
         {"roi": full, "exposure_us": 1000.0}),
        ("genicam viky.cti free run 200 Hz", "genicam",
         {"simulator": True, "frame_rate_hz": 200.0}),
        ("genicam viky.cti free run 20 Hz", "genicam", {"simulator": True, "frame_rate_hz": 20.0}),
        ("folder newest BMP", "folder", {"folder": str(folder), "settle_s": 0.0}),
    ]
    for label, driver, settings in setups:
        shape, figures = asyncio.run(grab_times(driver, settings))
        print(f"{label} {shape[1]}x{shape[0]}: {figures}")


if __name__ == "__main__":
    main()
