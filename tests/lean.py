"""The daemon as one process, for tests about something else.

By default the daemon spawns five worker interpreters (two view, one report, two simulated
camera renderers; pivotd/processes.py) before READY, which costs seconds per daemon start on 2
cores. Tests of faults, PLC handshakes, persistence or the page run the daemon with its work on
threads instead; tests/daemon_service/test_worker_processes.py, the demo and the cross-process
cell (tests/e2e/test_calibration.py) keep the default, so both forms stay covered.
"""

from __future__ import annotations

#: ``--set`` overrides / load_config overrides
ONE_PROCESS_SETS: tuple[str, ...] = ("worker_processes=false", "sim.render_processes=false")
#: the same as config keys (a YAML file)
ONE_PROCESS_KEYS: dict = {"worker_processes": False}
