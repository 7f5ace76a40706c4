"""The vision worker runs below the event loop's scheduling priority."""

import asyncio
import os
import threading

from pivotd.procedure.worker import WORKER_NICE_INCREMENT, run_in_vision_worker


def _thread_nice() -> tuple[int, int]:
    return threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def test_worker_is_one_lower_priority_thread() -> None:
    own = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    async def twice() -> list[tuple[int, int]]:
        return [await run_in_vision_worker(_thread_nice) for _ in range(2)]

    (tid1, nice1), (tid2, nice2) = asyncio.run(twice())
    assert tid1 == tid2 != threading.get_native_id()  # one dedicated thread, reused
    assert nice1 == nice2 == min(19, own + WORKER_NICE_INCREMENT)
    # the caller's own priority is untouched
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own


def test_daemon_shortens_the_gil_switch_interval() -> None:
    import sys

    import pytest

    from pivotd.threads import GIL_SWITCH_INTERVAL_S, shorten_gil_switch_interval

    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        shorten_gil_switch_interval()
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_INTERVAL_S)
        sys.setswitchinterval(0.0001)  # shorter already: kept
        shorten_gil_switch_interval()
        assert sys.getswitchinterval() == pytest.approx(0.0001)
    finally:
        sys.setswitchinterval(before)
