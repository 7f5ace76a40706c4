"""The simulated cameras' stale-frame faults (scene ``camera_faults`` kinds ``repeat_previous``
and ``frozen``), shared by the ``sim`` camera driver and the emulator feeder.

Both deliver the image of another moment under a fresh frame counter and timestamp, as a
camera whose pipeline re-sends an old buffer does: nothing in the frame's metadata shows it, so
only the image-follows-the-motion checks of the jobs (pivotd/procedure/motion_check.py) can
catch it.

* ``repeat_previous``: the image of the previous pose the robot rested at (the last frame
  delivered at the joints before the current ones): the stale frame from before the move.
* ``frozen``: the last frame delivered before the fault began, for every affected frame.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable
from typing import Any


@dataclasses.dataclass
class _ViewHistory:
    joints: Any = None  # the joints of the latest frame
    current: Any = None  # the latest true frame at those joints
    previous: Any = None  # the latest true frame at the joints before
    delivered: Any = None  # the frame delivered last
    frozen: Any = None  # the frame a frozen camera keeps delivering


class StaleFrames:
    """Per view, what was delivered, to re-deliver it under the stale faults (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._views: dict[str, _ViewHistory] = {}

    def deliver(self, view: str, joints: Any, frame: Any, kinds: Iterable[str]) -> Any:
        """The frame to deliver for ``frame`` (a CellFrame rendered at ``joints``) under the
        fault ``kinds`` in effect; records ``frame`` as the true frame at ``joints``."""
        kinds = set(kinds)
        with self._lock:
            h = self._views.setdefault(view, _ViewHistory())
            if h.joints != joints:
                h.previous, h.joints = h.current, joints
            h.current = frame
            out = frame
            if "frozen" in kinds:
                if h.frozen is None:
                    h.frozen = h.delivered if h.delivered is not None else frame
                out = h.frozen
            else:
                h.frozen = None
                if "repeat_previous" in kinds and h.previous is not None:
                    out = h.previous
            h.delivered = out
        if out is frame:
            return frame
        applied = "frozen" if "frozen" in kinds else "repeat_previous"
        return dataclasses.replace(out, grab_number=frame.grab_number, time_s=frame.time_s,
                                   faults=tuple(sorted({*frame.faults, applied})))
