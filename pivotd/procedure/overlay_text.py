"""Text on report pictures in a real typeface (DejaVu Sans, shipped with matplotlib).

OpenCV's Hershey fonts draw the zero slashed - "0.2 mm" reads as "Ø.2 mm", a diameter, on a
picture of a ball tip - and have no "µ". :func:`put_text` draws with Pillow (a matplotlib
dependency) instead, with OpenCV's calling convention: ``(x, y)`` is the left end of the
baseline, ``scale`` the Hershey scale the layout was made for (about the same text height),
``colour`` BGR like every other picture of the report.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

#: font pixel size per unit of Hershey scale (Hershey Simplex at 1.0 is ~22 px cap height)
PX_PER_SCALE = 30.0


@lru_cache(maxsize=32)
def _font(size_px: int, bold: bool) -> Any:
    from matplotlib import font_manager
    from PIL import ImageFont

    path = font_manager.findfont(font_manager.FontProperties(
        family="DejaVu Sans", weight="bold" if bold else "normal"))
    return ImageFont.truetype(path, size_px)


def _size_px(scale: float) -> int:
    return max(6, int(round(scale * PX_PER_SCALE)))


def text_size(text: str, scale: float, bold: bool = False) -> tuple[int, int]:
    """(width, height above the baseline) in px of ``text`` at ``scale``."""
    font = _font(_size_px(scale), bold)
    left, top, right, _bottom = font.getbbox(text, anchor="ls")
    return int(right - min(left, 0)), int(-top)


def put_text(image: np.ndarray, text: str, origin: tuple[int, int], scale: float,
             colour: tuple[int, ...] | int, bold: bool = False) -> None:
    """Draw ``text`` into ``image`` (uint8, grey or BGR, in place), baseline left at
    ``origin``."""
    from PIL import Image, ImageDraw

    if not text:
        return
    font = _font(_size_px(scale), bold)
    x, y = int(origin[0]), int(origin[1])
    left, top, right, bottom = font.getbbox(text, anchor="ls")
    h, w = image.shape[:2]
    x0, y0 = max(0, x + int(left) - 1), max(0, y + int(top) - 1)
    x1, y1 = min(w, x + int(right) + 2), min(h, y + int(bottom) + 2)
    if x0 >= x1 or y0 >= y1:
        return
    region = image[y0:y1, x0:x1]
    grey = region.ndim == 2
    patch = Image.fromarray(region if grey else region[:, :, ::-1].copy())
    fill: Any = int(colour) if grey and isinstance(colour, int) else (
        tuple(int(c) for c in colour[:3])[::-1] if not isinstance(colour, int) else colour)
    if grey and not isinstance(colour, int):
        fill = int(colour[0])
    ImageDraw.Draw(patch).text((x - x0, y - y0), text, font=font, fill=fill, anchor="ls")
    drawn = np.asarray(patch)
    region[...] = drawn if grey else drawn[:, :, ::-1]
