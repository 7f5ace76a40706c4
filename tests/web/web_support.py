"""Shared helpers of the status page / metrics / MQTT tests."""

from __future__ import annotations

import re
import socket
import time
import urllib.request
from pathlib import Path
from typing import Any

from pivotd.daemon.packml import State
from pivotd.plc import registers as reg
from tests.needs import require_binary  # noqa: F401 - the web tests import it from here

REPO = Path(__file__).resolve().parents[2]
FAST_SCENE = REPO / "config" / "scenes" / "fast.yaml"




def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def page_url(ready_message: str) -> str:
    m = re.search(r"page (https?://[0-9.]+:\d+/)", ready_message)
    assert m, ready_message
    return m.group(1)


def get_json(url: str, timeout: float = 5.0) -> Any:
    import json

    with urllib.request.urlopen(url, timeout=timeout) as response:
        return json.loads(response.read())


def wait_for(predicate: Any, timeout: float, what: str, interval: float = 0.1) -> Any:
    """``predicate()`` once it is truthy; an element the page has not drawn yet (selenium's
    NoSuchElementException) counts as not yet, like a falsy answer."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException

    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = predicate()
        except (NoSuchElementException, StaleElementReferenceException) as exc:
            last = exc
        else:
            if last:
                return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


class StubCore:
    """The parts of DaemonCore the hub reads."""

    def __init__(self, tool_ids: tuple[int, ...] = (1, 2)) -> None:
        self.image = reg.RegisterImage()
        self.state = State.IDLE
        self.error_code = 0
        self.job: Any = None
        self.tool_ids = frozenset(tool_ids)
        self.simulated = True
        self.watchdog_tripped = False
        self.watchdog_trips = 0


class StubDevices:
    robot_ok = True
    camera_ok = {"x": True, "y": False}


def record(tool: int, job_id: int, code: int, tcp: Any, when: float, **extra: Any) -> dict:
    names = {1: "pivot-calibration", 2: "verify", 3: "camera-to-robot-calibration",
             4: "repeatability"}
    out = {"seq": int(when) % 65536, "code": code, "message": "ok" if code == 0 else "failed",
           "job_id": job_id, "job": names[job_id], "tool_id": tool, "tcp_mm": tcp,
           "pivot_mm": None, "rms_mm": 0.0004, "max_mm": 0.0009, "poses_used": 8,
           "image_pairs": 10, "robot_moves": 12, "time": when, "duration_s": 5.5,
           "simulated": True, "details": {}}
    out.update(extra)
    return out
