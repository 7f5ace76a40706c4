"""MQTT publishing (paho-mqtt 2.x, the ``mqtt`` extra): state, progress and results.

Topics under ``mqtt.topic_prefix`` (default ``pivotd/<cell name>``); payloads are JSON with a
``schema`` name and version (docs/fleet.md has the full schema):

================================  =====  ======  ===============================================
topic                             QoS    retain  payload
================================  =====  ======  ===============================================
``<prefix>/status``               1      yes     ``online`` (birth) / ``offline`` (last will,
                                                 and on a clean stop) - plain text, the usual
                                                 availability convention
``<prefix>/info``                 1      yes     ``pivotd.info/1``: version, config hash, cell
``<prefix>/state``                1      yes     ``pivotd.state/2`` on every PackML change
``<prefix>/progress``             0      no      ``pivotd.progress/1`` per pose (live only)
``<prefix>/result/<tool>``        1      yes     ``pivotd.result/1`` for every finished job
================================  =====  ======  ===============================================

Results are never lost within the bound: each is first appended to an on-disk buffer
(``<state_dir>/mqtt-buffer.jsonl``, fsynced) and removed from it only when the broker has
acknowledged it (PUBACK). While the broker is away paho keeps the QoS 1 messages and sends them
after it reconnects; after a restart of pivotd the buffer's entries are published again. At
most ``mqtt.buffer_max`` results wait; beyond that the oldest is dropped from the buffer and
logged (error 702) - it stays in the results history. A result may arrive twice (QoS 1: a
PUBACK lost with the connection); its ``seq`` and ``time`` identify it.

The event loop builds the payloads (it owns the hub) and puts them on a queue; one worker
thread owns the buffer and the paho client calls; paho's own thread does the network.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt

from pivotd.errors import MqttBufferOverflow, MqttUnavailable
from pivotd.plc.registers import ACTIVE_TOOL
from pivotd.web.server import dumps

log = logging.getLogger("pivotd.mqtt")

BUFFER_FILE = "mqtt-buffer.jsonl"
STATE_SCHEMA = "pivotd.state/2"  # 2: ``error`` is an object (as in results) or null
PROGRESS_SCHEMA = "pivotd.progress/1"
INFO_SCHEMA = "pivotd.info/1"
ONLINE, OFFLINE = "online", "offline"


#: keys holding unix times (s): rounded to the ms; every other float to 1e-6 (1 nm in mm)
_TIME_KEYS = frozenset({"time", "started", "since"})


def tidy(value: Any, key: str = "") -> Any:
    """Floats rounded for the wire (a float's 17 digits say nothing a reader can use):
    times to the ms, everything else (mm, s, deg) to 6 decimals; recursively."""
    if isinstance(value, float):
        return round(value, 3 if key in _TIME_KEYS else 6)
    if isinstance(value, dict):
        return {k: tidy(v, k) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [tidy(v, key) for v in value]
    return value


def wire_json(value: Any) -> str:
    """An MQTT JSON payload: tidied floats, NaN as null."""
    return dumps(tidy(value))


def topic_segment(text: str) -> str:
    """``text`` made safe as one topic level (no ``/ + #``, no spaces)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "cell"


def default_prefix(cell: str) -> str:
    return f"pivotd/{topic_segment(cell)}"


class ResultBuffer:
    """Results waiting for the broker's PUBACK, kept in an append-only, fsynced file.

    Lines: ``{"add": id, "topic": ..., "payload": ...}`` and ``{"ack": id}``; the file is
    rewritten (atomically) without the acknowledged entries when it has grown. Thread-safe
    enough for its one user: the publisher's worker thread.
    """

    def __init__(self, path: Path, limit: int) -> None:
        self.path = path
        self.limit = limit
        self.pending: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.dropped = 0
        self._next = 1
        self._lines = 0
        self._load()

    def _load(self) -> None:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return
        except OSError as exc:
            log.error("mqtt buffer %s unreadable (%s); starting empty", self.path, exc)
            return
        for n, line in enumerate(text.splitlines(), 1):
            try:
                item = json.loads(line)
            except ValueError:
                log.warning("mqtt buffer %s line %d torn (a crash during a write); skipped",
                            self.path, n)
                continue
            if "add" in item:
                self.pending[int(item["add"])] = item
            elif "ack" in item:
                self.pending.pop(int(item["ack"]), None)
        self._next = max(self.pending, default=0) + 1
        if self.pending:
            log.info("mqtt buffer: %d results from before the restart wait for the broker",
                     len(self.pending))
        self._compact()

    def _append(self, item: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as fh:
            fh.write(json.dumps(item, separators=(",", ":")) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self._lines += 1
        if self._lines > 2 * len(self.pending) + 100:
            self._compact()

    def _compact(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "w") as fh:
                for item in self.pending.values():
                    fh.write(json.dumps(item, separators=(",", ":")) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            self._lines = len(self.pending)
        except OSError as exc:
            log.error("mqtt buffer %s not compacted: %s", self.path, exc)

    def add(self, topic: str, payload: str) -> dict[str, Any]:
        item = {"add": self._next, "topic": topic, "payload": payload, "time": time.time()}
        self._next += 1
        self.pending[item["add"]] = item
        while len(self.pending) > self.limit:
            old_id, old = self.pending.popitem(last=False)
            self.dropped += 1
            err = MqttBufferOverflow(f"mqtt: buffer full ({self.limit} results); dropped the "
                                     f"oldest, {old['topic']} from {old['time']:.0f}")
            log.error("error %d: %s", err.code, err)
            self._append({"ack": old_id})
        self._append(item)
        return item

    def ack(self, item_id: int) -> None:
        if self.pending.pop(item_id, None) is not None:
            self._append({"ack": item_id})


class MqttPublisher:
    """Publishes the hub's events to the broker of ``mqtt`` (a :class:`MqttConfig`)."""

    def __init__(self, config: Any, hub: Any, state_dir: Path, cell: str,
                 config_dir: Path | None = None) -> None:
        self.config = config
        self.hub = hub
        self.cell = cell
        self.prefix = config.topic_prefix or default_prefix(cell)
        self.buffer = ResultBuffer(Path(state_dir) / BUFFER_FILE, config.buffer_max)
        self.connected = threading.Event()
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._mids: dict[int, int] = {}  # paho message id -> buffer id
        self._worker: threading.Thread | None = None
        # the birth's payloads, kept up to date by the event loop (read by the worker)
        self._info = ""
        self._state = ""
        self._stopping = False
        self.client = self._make_client(config_dir or Path.cwd())

    # --- client -----------------------------------------------------------------------------
    def _make_client(self, config_dir: Path) -> mqtt.Client:
        cfg = self.config
        client_id = cfg.client_id or f"pivotd-{topic_segment(self.cell)}"
        client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                             clean_session=True)
        client.will_set(f"{self.prefix}/status", OFFLINE, qos=1, retain=True)
        if cfg.username is not None:
            client.username_pw_set(cfg.username, cfg.password)
        if cfg.tls is not None:
            def resolve(p: Path | None) -> str | None:
                if p is None:
                    return None
                p = Path(p).expanduser()
                return str(p if p.is_absolute() else config_dir / p)
            try:
                client.tls_set(ca_certs=resolve(cfg.tls.ca), certfile=resolve(cfg.tls.cert),
                               keyfile=resolve(cfg.tls.key))
            except (OSError, ValueError) as exc:
                raise MqttUnavailable(f"mqtt.tls: {exc}") from exc
        client.reconnect_delay_set(min_delay=1, max_delay=10)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        return client

    def start(self) -> None:
        """Connect in the background (a broker that is away is retried every 1-10 s)."""
        self._info = wire_json({
            "schema": INFO_SCHEMA, "cell": self.cell, "version": self.hub.version,
            "config_hash": self.hub.config_hash, "started": self.hub.started,
            "topic_prefix": self.prefix})
        self._state = self._state_payload(None)
        self.hub.add_listener(self._on_event)
        self._worker = threading.Thread(target=self._work, name="mqtt-publisher", daemon=True)
        self._worker.start()
        # results from before a restart: published once, in order, as soon as possible
        for item in list(self.buffer.pending.values()):
            self._queue.put(("resend", item))
        self.client.connect_async(self.config.host, self.config.port,
                                  keepalive=self.config.keepalive_s)
        self.client.loop_start()
        log.info("MQTT: publishing to %s:%d under %s/", self.config.host, self.config.port,
                 self.prefix)

    async def stop(self, timeout_s: float = 2.0) -> None:
        """Say ``offline`` (a clean stop is not a crash: the last will is not sent), wait a
        little for the buffered results' acknowledgements, disconnect."""
        import asyncio

        self.hub.remove_listener(self._on_event)
        self._stopping = True  # our own disconnect: not a warning
        done = threading.Event()
        self._queue.put(("stop", done))
        await asyncio.get_running_loop().run_in_executor(None, done.wait, timeout_s + 1.0)
        self.client.disconnect()
        self.client.loop_stop()

    # --- paho callbacks (paho's network thread) --------------------------------------------
    def _on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        if getattr(reason, "is_failure", False):
            log.error("MQTT: broker refused the connection: %s", reason)
            return
        log.info("MQTT: connected to %s:%d", self.config.host, self.config.port)
        self.connected.set()
        self._queue.put(("birth",))

    def _on_disconnect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                       properties: Any) -> None:
        if self._stopping:
            log.info("MQTT: disconnected (daemon stopping)")
        elif self.connected.is_set():
            log.warning("MQTT: disconnected (%s); results are kept until the broker is back",
                        reason)
        self.connected.clear()

    def _on_publish(self, client: mqtt.Client, userdata: Any, mid: int, reason: Any,
                    properties: Any) -> None:
        self._queue.put(("ack", mid))

    # --- hub events (event loop thread): build the payload, queue it ---------------------
    def _on_event(self, kind: str, payload: dict[str, Any]) -> None:
        p = self.prefix
        if kind == "state":
            self._state = self._state_payload(payload)
            self._queue.put(("publish", f"{p}/state", self._state, 1, True))
        elif kind == "progress":
            body = wire_json({"schema": PROGRESS_SCHEMA, "cell": self.cell,
                          "tool_id": self.hub.core.image[ACTIVE_TOOL], **payload})
            self._queue.put(("progress", f"{p}/progress", body))
        elif kind == "result":
            summary = dict(payload, cell=self.cell)
            self._queue.put(("result", f"{p}/result/{summary['tool_id']}", wire_json(summary)))

    # --- worker thread -----------------------------------------------------------------------
    def _publish(self, topic: str, payload: str, qos: int, retain: bool) -> int | None:
        info = self.client.publish(topic, payload, qos=qos, retain=retain)
        if info.rc not in (mqtt.MQTT_ERR_SUCCESS, mqtt.MQTT_ERR_NO_CONN):
            log.warning("MQTT: publish to %s failed: %s", topic, mqtt.error_string(info.rc))
            return None
        return info.mid

    def _state_payload(self, event: dict[str, Any] | None) -> str:
        snap = self.hub.snapshot()
        error = snap["error"]
        return wire_json({
            "schema": STATE_SCHEMA, "cell": self.cell, "time": time.time(),
            "state": snap["state"]["name"], "state_code": snap["state"]["code"],
            "previous": (event or {}).get("old"),
            # the same object as a result's error, with the failed job's own message
            "error_code": error["code"],
            "error": None if not error["code"] else {
                "code": error["code"], "name": error["name"], "meaning": error["meaning"],
                "message": error.get("message", "")},
            "job_id": snap["job"]["job_id"], "job": snap["job"]["job"],
            "tool_id": snap["job"]["tool_id"],
            "progress_percent": snap["job"]["progress_percent"],
        })

    def _work(self) -> None:
        while True:
            op = self._queue.get()
            try:
                if self._handle(op):
                    return
            except Exception:
                log.exception("MQTT worker: %s failed", op[0])

    def _handle(self, op: tuple[Any, ...]) -> bool:
        kind = op[0]
        p = self.prefix
        if kind == "birth":
            self._publish(f"{p}/status", ONLINE, 1, True)
            self._publish(f"{p}/info", self._info, 1, True)
            self._publish(f"{p}/state", self._state, 1, True)
        elif kind == "publish":
            self._publish(op[1], op[2], op[3], op[4])
        elif kind == "progress":
            if self.connected.is_set():  # stale progress is worth nothing later
                self._publish(op[1], op[2], 0, False)
        elif kind == "result":
            self._send_buffered(self.buffer.add(op[1], op[2]))
        elif kind == "resend":
            if op[1]["add"] in self.buffer.pending:
                self._send_buffered(op[1])
        elif kind == "ack":
            item_id = self._mids.pop(op[1], None)
            if item_id is not None:
                self.buffer.ack(item_id)
        elif kind == "stop":
            done: threading.Event = op[1]
            if self.connected.is_set():
                info = self.client.publish(f"{p}/status", OFFLINE, qos=1, retain=True)
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and (self._mids or not info.is_published()):
                    try:
                        item = self._queue.get(timeout=0.05)
                    except queue.Empty:
                        continue
                    if item[0] == "ack":
                        self._handle(item)
            done.set()
            return True
        return False

    def _send_buffered(self, item: dict[str, Any]) -> None:
        mid = self._publish(item["topic"], item["payload"], 1, True)
        if mid is not None:
            self._mids[mid] = item["add"]
