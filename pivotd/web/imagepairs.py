"""Which image pair the status page shows from a job's (or a report folder's) image names."""

from __future__ import annotations

import re
from collections.abc import Sequence

#: a failed job's offending frame (pivotd.procedure.motion_check.violation_images)
_FAILED_FRAME = re.compile(r"motion_(?P<pose>.+)_(?P<view>[xy])_current")


def newest_pair(names: Sequence[str]) -> tuple[str, str, str] | None:
    """(label, x name, y name) of the image pair to show from a job's image names (oldest
    first): the newest ``<stem>_x`` / ``<stem>_y`` pair, except that a failed job's offending
    frame (``motion_<pose>_<view>_current``) takes its view's place, labelled
    ``<pose> (failed)``: the page shows the frames the job failed on, not the pose before."""
    present = set(names)
    pair = None
    for name in reversed(names):
        if name.endswith("_x") and f"{name[:-2]}_y" in present:
            pair = (name[:-2], name, f"{name[:-2]}_y")
            break
    failed = {m["view"]: (m["pose"], n) for n in names if (m := _FAILED_FRAME.fullmatch(n))}
    if not failed:
        return pair
    pose = next(iter(failed.values()))[0]
    views = {}
    for view in ("x", "y"):
        if view in failed:
            views[view] = failed[view][1]
        elif pair is not None:
            views[view] = pair[1] if view == "x" else pair[2]
        else:
            views[view] = failed[next(iter(failed))][1]  # the one view that has a frame
    return f"{pose} (failed)", views["x"], views["y"]
