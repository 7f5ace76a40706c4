"""The status page's worker thread, below the event loop's priority (pivotd.threads), for its
heavier work: drawing overlays, serialising long histories. One per process, made on first
use, shared by the hub and the server."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from pivotd.threads import background_executor

_executor: ThreadPoolExecutor | None = None


def web_executor() -> ThreadPoolExecutor:
    """The page's one low-priority worker thread."""
    global _executor
    if _executor is None:
        _executor = background_executor(1, "pivotd-web")
    return _executor
