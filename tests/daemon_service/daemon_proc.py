"""Run `pivotd run` as a subprocess with a NOTIFY_SOCKET, and talk to it as a PLC would."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymodbus.client import ModbusTcpClient

from tests.lean import ONE_PROCESS_SETS

REPO = Path(__file__).resolve().parents[2]
#: the default cell at 20x real time with 1024 x 1024 frames: a real calibration in seconds
SCENE = REPO / "tests" / "e2e" / "scenes" / "small-frames.yaml"
FAKE_FACTORY = "tests.daemon_service.fake_jobs:make_job"


class Daemon:
    """`python -m pivotd run ...` with its own notify socket; PLC port learned from STATUS."""

    def __init__(self, tmp: Path, *, extra: list[str] = (), config: Path | None = None,
                 fake_jobs: bool = True, env: dict[str, str] | None = None,
                 watchdog_usec: int | None = None, one_process: bool = True) -> None:
        """``one_process``: the daemon's work on threads (tests/lean.py); False: the default
        worker processes."""
        self.tmp = tmp
        self.notify_path = tmp / f"notify-{time.monotonic_ns()}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.notify_path))
        self.messages: list[str] = []
        self._seen = 0  # messages already returned by wait_message
        self._cond = threading.Condition()
        self._collector = threading.Thread(target=self._collect, daemon=True)
        self._collector.start()
        args = [sys.executable, "-m", "pivotd", "run"]
        if config is not None:
            args += ["--config", str(config)]
        else:
            args += ["--set", f"sim.scene={SCENE}"]
        # http.port=0: a free port for the status page (8020 may be another daemon's)
        args += ["--set", "plc.port=0", "--set", "http.port=0",
                 "--set", f"state_dir={tmp / 'state'}"]
        if one_process:
            for override in ONE_PROCESS_SETS:
                args += ["--set", override]
        if not any(str(item).startswith("opcua") for item in extra):
            # the OPC UA server costs ~2 s of CPU at start-up (asyncua's address space);
            # tests/opcua starts it where it is the subject
            args += ["--set", "opcua=null"]
        args += list(extra)
        if fake_jobs:
            args += ["--job-factory", FAKE_FACTORY]
        full_env = dict(os.environ)
        full_env.pop("WATCHDOG_PID", None)
        full_env.pop("WATCHDOG_USEC", None)
        full_env["NOTIFY_SOCKET"] = str(self.notify_path)
        full_env["PYTHONPATH"] = str(REPO)
        if watchdog_usec:
            full_env["WATCHDOG_USEC"] = str(watchdog_usec)
        full_env.update(env or {})
        self.log_path = tmp / f"daemon-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, cwd=REPO, env=full_env, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        self.port = 0
        self.client: ModbusTcpClient | None = None

    # --- notify socket --------------------------------------------------------------------
    def _collect(self) -> None:
        # drain the socket all the time, as systemd does (a full queue would drop messages)
        self.sock.settimeout(0.2)
        while True:
            try:
                msg = self.sock.recv(65536).decode()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._cond:
                self.messages.append(msg)
                self._cond.notify_all()

    def wait_message(self, prefix: str, timeout: float = 30.0) -> str:
        """The next datagram (after the last one returned) with a line starting ``prefix``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._seen < len(self.messages):
                    msg = self.messages[self._seen]
                    self._seen += 1
                    if any(line.startswith(prefix) for line in msg.split("\n")):
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"no {prefix} within {timeout} s; got {self.messages}\n{self.log()}")
                if self.proc.poll() is not None:
                    self._cond.wait(0.3)  # the last datagrams may still be in the socket
                    if self._seen == len(self.messages):
                        raise AssertionError(
                            f"daemon exited {self.proc.returncode}:\n{self.log()}")
                    continue
                self._cond.wait(min(left, 0.2))

    def wait_ready(self, timeout: float = 30.0) -> int:
        msg = self.wait_message("READY=1", timeout)
        m = re.search(r"PLC [0-9.]+:(\d+)", msg)
        assert m, msg
        self.port = int(m.group(1))
        self.client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=3)
        assert self.client.connect()
        return self.port

    # --- PLC side ---------------------------------------------------------------------------
    def read(self, address: int, count: int = 1) -> list[int]:
        assert self.client is not None
        rr = self.client.read_holding_registers(address, count=count)
        assert not rr.isError(), rr
        return list(rr.registers)

    def floats(self, address: int, count: int) -> list[float]:
        assert self.client is not None
        regs = self.read(address, 2 * count)
        value = self.client.convert_from_registers(regs, self.client.DATATYPE.FLOAT32,
                                                   word_order="big")
        return list(value) if isinstance(value, list) else [value]

    def command(self, code: int, seq: int, job: int = 0, tool: int = 0) -> None:
        assert self.client is not None
        rr = self.client.write_registers(17, [code, seq, job, tool])
        assert not rr.isError(), rr

    def write(self, address: int, values: list[int]):  # noqa: ANN201 - pymodbus response
        assert self.client is not None
        return self.client.write_registers(address, values)

    def wait_state(self, *states: int, timeout: float = 30.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            state = self.read(2)[0]
            if state in states:
                return state
            time.sleep(0.05)
        raise AssertionError(f"state {self.read(2)[0]} not in {states}\n{self.log()}")

    # --- process ----------------------------------------------------------------------------
    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def terminate(self, timeout: float = 15.0) -> tuple[int, float]:
        """SIGTERM; (exit code, seconds until exit)."""
        if self.client is not None:
            self.client.close()
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout)
        return rc, time.monotonic() - t0

    def kill(self) -> None:
        if self.client is not None:
            self.client.close()
        self.proc.kill()
        self.proc.wait(10)

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._log.close()
        self.sock.close()
