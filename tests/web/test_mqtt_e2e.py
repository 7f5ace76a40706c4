"""A real Mosquitto broker (Debian's ``mosquitto``) and a paho subscriber (a historian).

The subscriber has a persistent session (clean_session false, QoS 1), as a historian would,
and the broker persists it across its own restart. The daemon runs the fake jobs (TCP =
(0.1 * tool, 0.01 * job, nominal z - 0.5) mm). Seen in order: the birth, every state change of
a calibration, its result (retained: a late subscriber gets it); with the broker stopped, two
results, a daemon restart (its buffer on disk), one more result; the broker back: all three
arrive, none lost, at most the QoS 1 duplicate each; kill -9 of the daemon: the last will.
"""

from __future__ import annotations

import getpass
import json
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest

from tests.daemon_service.daemon_proc import Daemon
from tests.web.web_support import free_port, require_binary, wait_for

pytestmark = pytest.mark.slow

PREFIX = "pivotd/cell-m"


class Broker:
    def __init__(self, tmp: Path, binary: str) -> None:
        self.tmp = tmp
        self.binary = binary
        self.port = free_port()
        (tmp / "mosq").mkdir()
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(
            # user: started as root, mosquitto would drop to user "mosquitto", which cannot
            # write its persistence file (the historian's session) into the test's tmp dir
            f"user {getpass.getuser()}\n"
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\n"
            f"persistence true\npersistence_location {tmp / 'mosq'}/\n"
            "autosave_interval 1\n")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        log = open(self.tmp / "mosquitto.log", "ab")
        self.proc = subprocess.Popen([self.binary, "-c", str(self.conf)], stdout=log,
                                     stderr=subprocess.STDOUT)
        import socket

        def listening() -> bool:
            assert self.proc is not None and self.proc.poll() is None, self.log()
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", self.port)) == 0

        wait_for(listening, 20, "mosquitto listening")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: mosquitto saves its persistence db
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def log(self) -> str:
        return (self.tmp / "mosquitto.log").read_text(errors="replace")


class Subscriber:
    def __init__(self, port: int, client_id: str, clean: bool) -> None:
        import paho.mqtt.client as mqtt

        self.messages: list[tuple[str, str, bool]] = []
        self.lock = threading.Lock()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                                  clean_session=clean)
        self.client.on_connect = lambda c, *a: c.subscribe(f"{PREFIX}/#", qos=1)
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(1, 2)
        self.client.connect_async("127.0.0.1", port, keepalive=10)
        self.client.loop_start()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self.lock:
            self.messages.append((msg.topic, msg.payload.decode(), bool(msg.retain)))

    def on(self, topic: str) -> list[tuple[str, bool]]:
        with self.lock:
            return [(p, r) for t, p, r in self.messages if t == f"{PREFIX}/{topic}"]

    def states(self) -> list[str]:
        return [json.loads(p)["state"] for p, _ in self.on("state")]

    def results(self) -> list[dict[str, Any]]:
        return [json.loads(p) for p, _ in self.on("result/1")]

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def _calibrate(daemon: Daemon, seq: int, job: int) -> None:
    daemon.command(1, seq)  # Reset (from Stopped or Complete)
    daemon.wait_state(4)
    daemon.command(2, seq + 1, job=job, tool=1)
    daemon.wait_state(17)


def test_birth_states_retained_result_buffer_and_last_will(tmp_path: Path) -> None:
    broker = Broker(tmp_path, require_binary("mosquitto", "/usr/sbin/mosquitto"))
    mqtt_set = ["--set", f"mqtt={{host: 127.0.0.1, port: {broker.port}}}",
                "--set", "cell.name=cell-m"]
    daemons: list[Daemon] = []
    historian = late = None
    try:
        broker.start()
        historian = Subscriber(broker.port, "historian", clean=False)
        wait_for(lambda: historian.client.is_connected(), 10, "historian connected")
        daemon = Daemon(tmp_path, extra=mqtt_set)
        daemons.append(daemon)
        daemon.wait_ready(timeout=60)
        wait_for(lambda: ("online", True) in historian.on("status")
                 or ("online", False) in historian.on("status"), 20, "birth")
        info = json.loads(wait_for(lambda: historian.on("info"), 10, "info")[0][0])
        assert info["schema"] == "pivotd.info/1" and info["cell"] == "cell-m"

        _calibrate(daemon, 1, job=1)
        wait_for(lambda: historian.results(), 20, "the result")
        wait_for(lambda: "Complete" in historian.states(), 20, "Complete")
        states = historian.states()
        assert states[0] == "Stopped", states  # the birth's state
        assert states[states.index("Resetting"):] == [
            "Resetting", "Idle", "Starting", "Execute", "Completing", "Complete"], states
        first = historian.results()[0]
        assert first["schema"] == "pivotd.result/1" and first["code"] == 0
        assert first["tcp_mm"] == pytest.approx([0.1, 0.01, -120.5])
        assert first["tcp_u95_mm"] is None or first["tcp_u95_mm"] > 0

        late = Subscriber(broker.port, "late-dashboard", clean=True)
        retained = wait_for(lambda: late.on("result/1"), 10, "retained result")
        assert retained[0][1] is True and json.loads(retained[0][0])["seq"] == first["seq"]
        assert ("online", True) in late.on("status")
        late.close()
        late = None

        # --- the broker goes away: two results, a daemon restart, one more ----------------
        broker.stop()
        _calibrate(daemon, 3, job=2)
        _calibrate(daemon, 5, job=4)
        produced = [daemon.read(32)[0]]  # RESULT_SEQ of the last one
        rc, _ = daemon.terminate()
        assert rc == 0, daemon.log()
        buffer = tmp_path / "state" / "mqtt-buffer.jsonl"
        pending = [json.loads(x) for x in buffer.read_text().splitlines()]
        assert len([p for p in pending if "add" in p]) >= 2
        daemon = Daemon(tmp_path, extra=mqtt_set)
        daemons.append(daemon)
        daemon.wait_ready(timeout=60)
        _calibrate(daemon, 7, job=1)
        produced.append(daemon.read(32)[0])
        assert produced == [6, 8]

        broker.start()
        expected = [2, 4, 6, 8]  # every Start's CMD_SEQ, in order
        try:
            wait_for(lambda: sorted({r["seq"] for r in historian.results()}) == expected, 60,
                     "every result after the broker came back")
        except AssertionError as exc:
            seen = [(r["seq"], r["job_id"]) for r in historian.results()]
            mqtt_log = [line for line in daemon.log().splitlines() if "mqtt" in line.lower()]
            raise AssertionError(f"{exc}; seen {seen}; buffer {buffer.read_text()}; "
                                 f"daemon: {mqtt_log}; broker: {broker.log()[-3000:]}") from None
        seqs = [r["seq"] for r in historian.results()]
        assert [s for i, s in enumerate(seqs) if s not in seqs[:i]] == expected, seqs
        assert all(seqs.count(s) <= 2 for s in expected), seqs  # QoS 1: at most a re-send
        jobs = {r["seq"]: r["job_id"] for r in historian.results()}
        assert jobs == {2: 1, 4: 2, 6: 4, 8: 1}
        wait_for(lambda: not [json.loads(x) for x in buffer.read_text().splitlines()
                              if "add" in json.loads(x)] or _all_acked(buffer), 20,
                 "the buffer emptied by the acknowledgements")

        # --- kill -9: the broker sends the last will ----------------------------------------
        wait_for(lambda: historian.on("status")[-1][0] == "online", 20, "online again")
        daemon.proc.send_signal(signal.SIGKILL)
        daemon.proc.wait(10)
        wait_for(lambda: historian.on("status")[-1][0] == "offline", 30, "the last will")
        assert "Error saving" not in broker.log()  # the historian's session was persisted
    finally:
        for sub in (historian, late):
            if sub is not None:
                sub.close()
        for d in daemons:
            if d.proc.poll() is None:
                d.terminate()
        broker.stop()


def _all_acked(buffer: Path) -> bool:
    pending: set[int] = set()
    for line in buffer.read_text().splitlines():
        item = json.loads(line)
        if "add" in item:
            pending.add(item["add"])
        else:
            pending.discard(item["ack"])
    return not pending


def _decimals(value: Any) -> int:
    """The most decimals of any float in a JSON value."""
    if isinstance(value, float):
        text = repr(value)
        return len(text.split(".")[1]) if "." in text and "e" not in text else 0
    if isinstance(value, dict):
        return max([_decimals(v) for v in value.values()] or [0])
    if isinstance(value, list):
        return max([_decimals(v) for v in value] or [0])
    return 0


def test_state_and_result_payloads_as_a_fleet_reads_them(tmp_path: Path) -> None:
    """A failed job (305) and a good one through a real Mosquitto: the state's ``error`` is an
    object like a result's, with the job's own message and the code's one-line meaning (no
    source path); Starting already names the job; floats are rounded (times to the ms,
    lengths to 1e-6 mm); a result's time has its milliseconds; a clean stop logs no
    warning."""
    broker = Broker(tmp_path, require_binary("mosquitto", "/usr/sbin/mosquitto"))
    sub = None
    daemon = None
    try:
        broker.start()
        sub = Subscriber(broker.port, "dashboard", clean=True)
        wait_for(lambda: sub.client.is_connected(), 10, "subscriber connected")
        daemon = Daemon(tmp_path, extra=["--set", f"mqtt={{host: 127.0.0.1, port: "
                                         f"{broker.port}}}", "--set", "cell.name=cell-m"],
                        env={"PIVOTD_FAKE_JOB2_FAIL": "305"})
        daemon.wait_ready(timeout=60)
        wait_for(lambda: sub.on("state"), 20, "the birth's state")
        daemon.command(1, 1)
        daemon.wait_state(4)
        daemon.command(2, 2, job=2, tool=1)
        daemon.wait_state(9)
        states = wait_for(lambda: [json.loads(p) for p, _ in sub.on("state")
                                   if json.loads(p)["state"] == "Aborted"] and
                          [json.loads(p) for p, _ in sub.on("state")], 20, "Aborted")
        assert all(s["schema"] == "pivotd.state/2" for s in states)
        starting = next(s for s in states if s["state"] == "Starting")
        assert (starting["job_id"], starting["job"], starting["tool_id"]) == (2, "verify", 1)
        aborted = next(s for s in states if s["state"] == "Aborted")
        error = aborted["error"]
        assert error["code"] == aborted["error_code"] == 305
        assert error["name"] == "ImageDoesNotFollowRobot"
        assert error["message"] == "fake job 2: failed at pose 3 (x-image 0.00 % changed)"
        assert error["meaning"].startswith("The image does not follow the robot: ")
        assert ".py" not in error["meaning"] and "  " not in error["meaning"]
        idle = next(s for s in states if s["state"] == "Idle")
        assert idle["error"] is None
        failed = wait_for(lambda: sub.results(), 20, "the failure's result")[-1]
        assert failed["error"] == {"code": 305, "name": "ImageDoesNotFollowRobot",
                                   "meaning": error["meaning"]}
        assert failed["message"] == error["message"]
        assert (failed["poses_used"], failed["image_pairs"], failed["robot_moves"]) == (2, 1, 3)
        assert isinstance(failed["id"], int) and failed["id"] >= 1
        daemon.command(9, 3)  # Clear
        daemon.wait_state(2)
        daemon.command(1, 4)
        daemon.wait_state(4)
        daemon.command(2, 5, job=1, tool=1)
        daemon.wait_state(17)
        good = wait_for(lambda: [r for r in sub.results() if r["code"] == 0], 20, "a result")[-1]
        assert good["id"] != failed["id"]
        assert isinstance(good["time"], float) and round(good["time"], 3) == good["time"]
        for p, _ in sub.on("state") + sub.on("result/1"):
            body = json.loads(p)
            times = [body.get("time")]
            assert all(_decimals(t) <= 3 for t in times), body
            assert _decimals(body) <= 6, body
        rc, _ = daemon.terminate()
        assert rc == 0
        log = daemon.log()
        assert "MQTT: disconnected (daemon stopping)" in log
        assert "<4>pivotd.mqtt" not in log, log  # no warning on a clean stop
        wait_for(lambda: sub.on("status")[-1][0] == "offline", 10, "offline on a clean stop")
    finally:
        if sub is not None:
            sub.close()
        if daemon is not None and daemon.proc.poll() is None:
            daemon.terminate()
        broker.stop()
