"""A cheap sanity check of every grabbed frame before the image pipeline sees it.

A frame without contrast (blank: no light; saturated: grossly over-exposed) or with whole
rows unexposed (a half-exposed frame: a trigger or strobe problem) is a camera problem, not a
measurement: it is refused with BadFrame (303) naming the camera, instead of letting the
vision fail later with a less telling message. The check samples every 8th pixel (about
80 000 of a 5 MP frame, well under a millisecond).

The thresholds rely on the backlit set-up: the background is bright, the tool a dark
silhouette that never covers a whole image row (it enters from one side and ends at its tip).
"""

from __future__ import annotations

import numpy as np

from pivotd.errors import BadFrame
from pivotd.protocols import Frame

#: fewest grey levels (DN) between the 1st and 99th percentile of a usable frame
MIN_CONTRAST_GREY = 40.0
#: a low-contrast frame darker than this (DN at the 99th percentile) is blank
DARK_FRAME_GREY = 128.0
#: a low-contrast frame with its 1st percentile at or above this (DN) is saturated
SATURATED_GREY = 250.0
#: a row whose mean is below this (DN) counts as unexposed
DARK_ROW_GREY = 40.0
#: largest fraction of unexposed rows accepted
MAX_DARK_ROW_FRACTION = 0.1
_STEP = 8


def check_frame(frame: Frame) -> None:
    """Raise BadFrame (303) if ``frame`` is not a usable 2-D uint8 image of the tool."""
    image = np.asarray(frame.image)
    if image.ndim != 2 or image.dtype != np.uint8 or min(image.shape) < 16:
        raise BadFrame(f"camera {frame.camera!r}: frame {frame.sequence} is not a 2-D uint8 "
                       f"image (shape {image.shape}, {image.dtype})")
    sample = image[::_STEP, ::_STEP].astype(np.float32)
    lo, hi = np.percentile(sample, [1.0, 99.0])
    if hi - lo < MIN_CONTRAST_GREY and (hi < DARK_FRAME_GREY or lo >= SATURATED_GREY):
        # a uniformly bright, unclipped frame is the backlight without the tool: that is the
        # vision's "no tool in view" (401), not a camera fault
        kind = "blank (no light)" if hi < DARK_FRAME_GREY else "saturated (over-exposed)"
        raise BadFrame(f"camera {frame.camera!r}: frame {frame.sequence} is {kind}: grey "
                       f"levels {lo:.0f}..{hi:.0f} DN")
    # a camera's window of the tip (frame.window) may be crossed by the tool from edge to
    # edge: the unexposed-rows test needs the whole frame
    dark = float(np.mean(sample.mean(axis=1) < DARK_ROW_GREY)) if frame.window is None else 0.0
    if dark > MAX_DARK_ROW_FRACTION:
        raise BadFrame(f"camera {frame.camera!r}: frame {frame.sequence} has {dark:.0%} of its "
                       "rows unexposed (half-exposed frame)")
