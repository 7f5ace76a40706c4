"""Suite-wide pytest settings."""

from __future__ import annotations

import os
from typing import Any


def pytest_xdist_auto_num_workers(config: Any) -> int:
    """``-n auto``: one worker more than the CPUs. Many tests wait on real time (daemon
    subprocesses starting, simulated moves at time scale 1, network time-outs), so an extra
    worker fills those waits: on the 2-core machine the suite took 469-487 s with 2 workers
    and 391 s with 3, with no test slower than its own bound."""
    return (os.cpu_count() or 1) + 1


def pytest_collection_modifyitems(session: Any, config: Any, items: list[Any]) -> None:
    """The tests marked slow (end-to-end, seconds each) first, the rest after, each in its
    collected order: the workers then share out the long tests while there are many short
    ones left to even out the end, instead of one long test starting last and running alone."""
    items[:] = ([i for i in items if i.get_closest_marker("slow") is not None]
                + [i for i in items if i.get_closest_marker("slow") is None])
