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
