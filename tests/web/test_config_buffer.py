"""Config of the http/mqtt sections and the MQTT result buffer (bounded, persisted, torn
lines), the error table and the state diagram derived from the packml table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pivotd.config import load_config
from pivotd.daemon.packml import TRANSITIONS, Command, State
from pivotd.errors import ConfigError, PivotdError
from pivotd.web.errortable import error_info, error_table
from pivotd.web.mqtt import ResultBuffer, default_prefix
from pivotd.web.statediagram import edges, state_diagram_svg
from tests.web.web_support import FAST_SCENE, REPO

BASE = REPO / "config" / "pivotd.yaml"


def _load(*sets: str):  # noqa: ANN202
    return load_config(BASE, [f"sim.scene={FAST_SCENE}", *sets])


def test_http_defaults_off_and_errors() -> None:
    config = _load()
    assert config.http is not None and (config.http.host, config.http.port) == ("127.0.0.1",
                                                                                 8020)
    assert config.mqtt is None  # MQTT is off unless configured
    assert _load("http=null").http is None
    assert _load("http.port=0", "http.allow=[10.1.0.0/16]").http.allow == ("10.1.0.0/16",)
    for bad, message in (("http.port=70000", "http.port: 70000"),
                         ("http.allow=[nonsense]", "http.allow[0]"),
                         ("http.bogus=1", "http.bogus: unknown key"),
                         ("http.tls={cert: a.pem}", "http.tls.key: required key is missing"),
                         ("mqtt={topic_prefix: 'a/#'}", "mqtt.topic_prefix"),
                         ("mqtt={password: x}", "mqtt.password: needs a username"),
                         ("mqtt={tls: {cert: c.pem}}", "mqtt.tls.cert, key"),
                         ("mqtt={port: 0}", "mqtt.port: 0")):
        with pytest.raises(ConfigError) as info:
            _load(bad)
        assert message in str(info.value), (bad, str(info.value))


def test_cell_name_and_topic_prefix() -> None:
    assert _load("cell.name='Line 3/Cell #2'").cell_name == "Line 3/Cell #2"
    assert default_prefix("Line 3/Cell #2") == "pivotd/Line-3-Cell-2"
    assert _load().cell_name  # the host name when not set


def test_result_buffer_bounded_persisted_and_torn_line(tmp_path: Path) -> None:
    path = tmp_path / "mqtt-buffer.jsonl"
    buf = ResultBuffer(path, limit=3)
    ids = [buf.add(f"t/{i}", json.dumps({"i": i}))["add"] for i in range(5)]
    assert list(buf.pending) == ids[2:] and buf.dropped == 2  # the oldest two dropped
    buf.ack(ids[3])
    again = ResultBuffer(path, limit=3)
    assert [json.loads(x["payload"])["i"] for x in again.pending.values()] == [2, 4]
    with open(path, "a") as fh:
        fh.write('{"add": 99, "topic": "t/x", "pay')  # a crash in the middle of a write
    third = ResultBuffer(path, limit=3)
    assert [x["topic"] for x in third.pending.values()] == ["t/2", "t/4"]
    assert third.add("t/5", "{}")["add"] > max(ids)  # ids never reused
    third.ack(ids[2])
    third.ack(ids[4])
    assert [x["topic"] for x in ResultBuffer(path, limit=3).pending.values()] == ["t/5"]


def test_error_table_covers_every_code() -> None:
    import pivotd.errors as errors

    table = error_table()
    for obj in vars(errors).values():
        if isinstance(obj, type) and issubclass(obj, PivotdError) and obj.code:
            assert obj.code in table, obj
    assert error_info(404)["name"] == "VerifyFailed"
    assert error_info(601)["name"] == "PlcWatchdogExpired"
    assert "unknown error code 999" in error_info(999)["meaning"]


def test_state_diagram_arrows_come_from_the_packml_table() -> None:
    drawn = {(a, b) for a, b, _ in edges()}
    assert (State.IDLE, State.STARTING) in drawn and (State.EXECUTE, State.COMPLETING) in drawn
    assert (State.COMPLETE, State.RESETTING) in drawn and (State.HELD, State.UNHOLDING) in drawn
    for (state, command), target in TRANSITIONS.items():
        if command not in (Command.STOP, Command.ABORT):
            assert (state, target) in drawn, (state, command)
    svg = state_diagram_svg()
    for state in (State.IDLE, State.EXECUTE, State.COMPLETE, State.ABORTED, State.HELD):
        assert f'id="st-{state.name.capitalize()}" data-state="{int(state)}"' in svg
