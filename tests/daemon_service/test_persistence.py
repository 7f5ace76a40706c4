"""ResultStore: fsync'd appends, torn last line tolerated and repaired, atomic transform."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pivotd.daemon import persistence
from pivotd.daemon.persistence import ResultStore, StateError


def _record(tool: int, seq: int, x: float) -> dict:
    return {"tool_id": tool, "seq": seq, "tcp_mm": np.array([x, 0.0, -120.0]),
            "rms_mm": np.float64(0.001)}


def test_append_fsyncs_each_line_and_keeps_last_per_tool(tmp_path: Path, monkeypatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(persistence.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    store = ResultStore(tmp_path / "state")
    store.append(_record(1, 1, 0.1))
    n_first = len(synced)
    store.append(_record(2, 2, 0.2))
    store.append(_record(1, 3, 0.3))
    assert n_first == 2  # the file, and the directory entry of the new file
    assert len(synced) == n_first + 2  # one fsync per later append
    lines = (tmp_path / "state" / "results.jsonl").read_text().splitlines()
    assert [json.loads(line)["seq"] for line in lines] == [1, 2, 3]
    assert json.loads(lines[0])["tcp_mm"] == [0.1, 0.0, -120.0]
    last = ResultStore(tmp_path / "state").last_results()
    assert {k: v["seq"] for k, v in last.items()} == {1: 3, 2: 2}
    assert last[1]["tcp_mm"] == [0.3, 0.0, -120.0]


def test_append_refuses_a_record_without_tool(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        ResultStore(tmp_path).append({"seq": 1})


@pytest.mark.parametrize("torn", [b'{"tool_id": 1, "seq": 9, "tcp', b'{"tool_id": 1}', b"\x00\x00"])
def test_torn_last_line_is_tolerated_and_repaired(tmp_path: Path, torn: bytes) -> None:
    store = ResultStore(tmp_path)
    store.append(_record(1, 1, 0.1))
    store.append(_record(2, 2, 0.2))
    path = tmp_path / "results.jsonl"
    intact = path.read_bytes()
    with open(path, "ab") as f:
        f.write(torn)  # a crash in the middle of an append: no newline
    reopened = ResultStore(tmp_path)
    assert reopened.torn_lines == 1
    assert reopened.records_read == 2
    assert {k: v["seq"] for k, v in reopened.last_results().items()} == {1: 1, 2: 2}
    assert path.read_bytes() == intact  # cut back to the last complete line
    assert (tmp_path / "results.jsonl.torn").read_bytes() == torn + b"\n"
    reopened.append(_record(1, 3, 0.3))
    assert [r["seq"] for r in ResultStore(tmp_path).history()] == [1, 2, 3]


def test_bad_line_in_the_middle_is_skipped_not_cut(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    path.write_text('{"tool_id": 1, "seq": 1}\nGARBAGE\n{"tool_id": 1, "seq": 2}\n')
    store = ResultStore(tmp_path)
    assert store.torn_lines == 0
    assert store.last_results()[1]["seq"] == 2
    assert path.read_text().count("\n") == 3


def test_transform_is_written_atomically(tmp_path: Path, monkeypatch) -> None:
    store = ResultStore(tmp_path)
    assert store.load_transform() is None
    a = np.arange(12, dtype=float).reshape(3, 4) / 10
    store.save_transform(a, {"time": 1234})
    assert np.allclose(np.array(store.load_transform()), a)
    assert store.load_transform_document()["time"] == 1234

    # a crash between writing the temp file and the rename leaves the old transform in place
    def crash(src: str, dst: str) -> None:
        raise OSError("power cut")

    monkeypatch.setattr(persistence.os, "replace", crash)
    with pytest.raises(OSError):
        store.save_transform(a * 2)
    assert np.allclose(np.array(store.load_transform()), a)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera_to_robot.json"]


def test_transform_rename_is_followed_by_a_directory_fsync(tmp_path: Path, monkeypatch) -> None:
    calls: list[str] = []
    real_replace, real_fsync_dir = os.replace, persistence.fsync_dir
    monkeypatch.setattr(persistence.os, "replace",
                        lambda s, d: (calls.append("rename"), real_replace(s, d)))
    monkeypatch.setattr(persistence, "fsync_dir",
                        lambda p: (calls.append(f"fsync {Path(p).name}"), real_fsync_dir(p)))
    ResultStore(tmp_path / "st").save_transform([[1.0, 0.0], [0.0, 1.0]])
    assert calls == ["rename", "fsync st"]


def test_hand_broken_transform_is_reported(tmp_path: Path) -> None:
    (tmp_path / "camera_to_robot.json").write_text("{broken")
    with pytest.raises(StateError) as err:
        ResultStore(tmp_path).load_transform()
    assert str(err.value).startswith(f"{tmp_path / 'camera_to_robot.json'}: not valid JSON")


def test_bad_complete_last_line_is_torn_and_bad_middle_line_before_a_torn_one_kept(
        tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    good = b'{"tool_id": 1, "seq": 1}\n'
    path.write_bytes(good + b'{"tool_id": 1, "se\n')  # a complete line, but not JSON, last
    store = ResultStore(tmp_path)
    assert store.torn_lines == 1 and path.read_bytes() == good
    assert (tmp_path / "results.jsonl.torn").read_bytes() == b'{"tool_id": 1, "se\n'

    path.write_bytes(good + b"GARBAGE\n" + b'{"tool_id": 2, "seq": 3}\n' + b'{"tool')
    store = ResultStore(tmp_path)
    assert store.torn_lines == 1
    assert path.read_bytes() == good + b"GARBAGE\n" + b'{"tool_id": 2, "seq": 3}\n'
    assert {k: v["seq"] for k, v in store.last_results().items()} == {1: 1, 2: 3}


def test_a_long_history_loads_with_the_last_record_per_tool(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    with open(path, "w") as f:
        for i in range(20000):
            f.write(json.dumps({"tool_id": i % 7 + 1, "seq": i, "details": {"x": [i] * 20}})
                    + "\n")
    store = ResultStore(tmp_path)
    assert store.records_read == 20000
    assert {k: v["seq"] for k, v in store.last_results().items()} == {
        t: 19999 - ((19999 - (t - 1)) % 7) for t in range(1, 8)}
    assert sum(1 for _ in store.records()) == 20000


def _health(radius_um: float) -> dict:
    return {"tip_radius_um": radius_um, "tip_radius_u95_um": 0.5,
            "out_of_roundness_um": 0.2, "out_of_roundness_u95_um": 0.1,
            "radius_spread_um": 0.2, "flat_um": 0.0, "ball_offset_um": 1.0,
            "ball_offset_u95_um": 0.1, "stem_angle_deg": 0.01, "stem_angle_u95_deg": 0.03,
            "ball_offset_um_xy": [1.0, 0.0], "stem_tilt_deg_xy": [0.01, 0.0], "views": 16,
            "axis_views": 16}


def test_first_health_per_tool_survives_a_restart(tmp_path: Path) -> None:
    store = ResultStore(tmp_path)
    store.append({"tool_id": 1, "seq": 1, "code": 403, "health": _health(499.0)})  # failed
    store.append({"tool_id": 1, "seq": 2, "code": 0})  # no figures
    store.append({"tool_id": 1, "seq": 3, "code": 0, "health": _health(500.0)})
    store.append({"tool_id": 1, "seq": 4, "code": 0, "health": _health(497.0)})
    store.append({"tool_id": 2, "seq": 5, "code": 0, "health": _health(300.0)})
    assert store.first_health(1)["seq"] == 3
    assert store.first_health(2)["seq"] == 5
    assert store.first_health(3) is None
    again = ResultStore(tmp_path)
    assert again.first_health(1)["seq"] == 3


def test_the_record_has_the_change_since_the_first_calibration(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from pivotd.calibration.tool_health import ToolHealth
    from pivotd.daemon.core import DaemonCore
    from pivotd.procedure.base import JobResult

    store = ResultStore(tmp_path)
    fake = SimpleNamespace(result_store=store, _tool_id=1)
    now = ToolHealth.from_json_dict(_health(497.0))
    first = DaemonCore._health_record(fake, JobResult("pivot-calibration", 1, health=now))
    assert first["change_since_first"] is None and first["tip_radius_um"] == 497.0
    store.append({"tool_id": 1, "seq": 7, "time": 100, "code": 0, "health": _health(500.0)})
    rec = DaemonCore._health_record(fake, JobResult("pivot-calibration", 1, health=now))
    assert rec["first_seq"] == 7 and rec["first_time"] == 100
    assert rec["change_since_first"]["tip_radius_um"]["change"] == pytest.approx(-3.0)
    assert rec["change_since_first"]["tip_radius_um"]["u95"] == pytest.approx(0.5 * 2 ** 0.5)
    assert rec["verdict"] is None
