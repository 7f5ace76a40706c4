"""Helpers of the camera tests: rendered test images, the Backend description, run()."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pivotd.drivers.sim.feeder import FrameFeeder
from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_view,
    tool_axis,
)
from pivotd.registry import DriverContext, create_driver

WIDTH = 320
HEIGHT = 240


def rendered_frame(index: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """A noisy backlit tool tip, shifted by ``index`` px along image x so frames differ."""
    camera = CameraModel(view="x", width_px=width, height_px=height, ppmm=40.0)
    conditions = ImagingConditions(noise_sigma_grey=2.0, dust_count=5, seed=index)
    pivot_mm = (0.0, 0.0, (index % 20) / 40.0)  # image x follows robot +z
    view = render_view(ToolShape(tip_radius_mm=0.8), pivot_mm, tool_axis(0.0, 0.0), camera,
                       conditions)
    return view.image


T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T]) -> T:
    """Run one coroutine on a fresh event loop (no pytest-asyncio in the venv)."""
    return asyncio.run(coro)


@dataclass
class Backend:
    """How to build cameras of one driver for the contract tests.

    ``settings(name)``: the settings of a working camera; ``stalled_settings(name)``: settings
    of a camera whose grabs time out; ``shape``: (H, W) of its frames; ``feed(name, image)``:
    make the camera's next frame ``image`` (None when the backend renders its own frames);
    ``context`` / ``stalled_context``: the DriverContext per camera name (default: key path
    only).
    """

    driver: str
    settings: Callable[[str], dict[str, Any]]
    stalled_settings: Callable[[str], dict[str, Any]]
    shape: tuple[int, int]
    feed: Callable[[str, np.ndarray], None] | None = None
    context: Callable[[str], DriverContext] | None = None
    stalled_context: Callable[[str], DriverContext] | None = None

    def make(self, name: str, stalled: bool = False, **overrides: Any) -> Any:
        settings = {"driver": self.driver}
        settings.update(self.stalled_settings(name) if stalled else self.settings(name))
        settings.update(overrides)
        context = (self.stalled_context or self.context) if stalled else self.context
        ctx = context(name) if context else DriverContext(key_path=f"cameras.{name}")
        return create_driver("camera", name, settings, ctx)


def feeder_for(tmp_path: Path, names: tuple[str, ...] = ("x", "y")) -> FrameFeeder:
    """A feeder with one folder per camera under ``tmp_path/frames``, pre-fed with frame 0."""
    current: dict[str, np.ndarray] = {n: rendered_frame(i) for i, n in enumerate(names)}
    feeder = FrameFeeder(lambda: dict(current), {n: tmp_path / "frames" / n for n in names})
    feeder.current = current  # type: ignore[attr-defined]
    feeder.feed_once()
    return feeder
