"""Nothing lost when the disk fails: a failed append is trimmed back, every
number is sanitised, an unwritable state dir is found before a job moves the robot, and
report folders a killed daemon left are finished or marked at start-up."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from pivotd.daemon.persistence import ResultStore, _jsonable
from pivotd.daemon.reports import recover_incomplete_reports, report_folder_name
from pivotd.errors import HistoryWriteFailed, StateDirNotWritable


def rec(seq: int, **extra) -> dict:
    return {"tool_id": 1, "seq": seq, "code": 0, "job": "pivot-calibration", **extra}


class FullDisk:
    """A write that takes ``room`` bytes, then fails with ENOSPC (a fault-injected disk)."""

    def __init__(self, room: int) -> None:
        self.room = room

    def __call__(self, fd: int, data: bytes) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = os.write(fd, data[: self.room])
        self.room -= n
        return n


@pytest.mark.parametrize("room", [0, 1, 17, 40])
def test_a_partial_write_on_a_full_disk_is_trimmed_back(tmp_path: Path, room: int,
                                                        monkeypatch) -> None:
    store = ResultStore(tmp_path)
    store.append(rec(1))
    store.append(rec(2))
    before = store.results_path.read_bytes()
    monkeypatch.setattr(store, "_write", FullDisk(room))
    with pytest.raises(HistoryWriteFailed, match="trimmed back") as exc:
        store.append(rec(3, tcp_mm=[0.1, 0.2, -120.0]))
    assert exc.value.code == 104
    assert store.results_path.read_bytes() == before  # no fragment left
    monkeypatch.undo()
    store.append(rec(4))  # space again: the next record is a line of its own
    reopened = ResultStore(tmp_path)
    assert reopened.torn_lines == 0
    assert [r["seq"] for r in reopened.history()] == [1, 2, 4]


def test_a_failed_fsync_is_trimmed_back_too(tmp_path: Path, monkeypatch) -> None:
    store = ResultStore(tmp_path)
    store.append(rec(1))

    def eio(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(store, "_fsync", eio)
    with pytest.raises(HistoryWriteFailed):
        store.append(rec(2))
    assert [r["seq"] for r in ResultStore(tmp_path).history()] == [1]


def test_a_fragment_left_by_a_crash_is_cut_before_the_next_append(tmp_path: Path) -> None:
    store = ResultStore(tmp_path)
    store.append(rec(1))
    with open(store.results_path, "ab") as f:
        f.write(b'{"tool_id": 1, "seq": 2, "tc')  # killed mid-write, daemon still running
    store.append(rec(3))
    assert [r["seq"] for r in ResultStore(tmp_path).history()] == [1, 3]
    assert (tmp_path / "results.jsonl.torn").read_bytes() == b'{"tool_id": 1, "seq": 2, "tc\n'


def test_every_number_is_sanitised() -> None:
    value = {"a": np.float64("nan"), "b": np.array([1.0, np.inf, -np.inf]),
             "c": float("inf"), "d": (np.int64(3), np.bool_(True)), "e": np.float32(0.5),
             "f": [np.array([[np.nan]])], "g": object()}
    clean = _jsonable(value)
    text = json.dumps(clean, allow_nan=False)
    assert clean["a"] is None and clean["b"] == [1.0, None, None] and clean["c"] is None
    assert clean["d"] == [3, True] and clean["e"] == 0.5 and clean["f"] == [[[None]]]
    assert isinstance(clean["g"], str) and "NaN" not in text


def test_a_good_result_with_nan_figures_is_stored(tmp_path: Path) -> None:
    store = ResultStore(tmp_path)
    store.append(rec(1, rms_mm=np.float64("nan"), details={"x": np.array([np.inf])}))
    (r,) = ResultStore(tmp_path).history()
    assert r["code"] == 0 and r["rms_mm"] is None and r["details"]["x"] == [None]


def test_check_writable_names_the_state_dir(tmp_path: Path, monkeypatch) -> None:
    store = ResultStore(tmp_path)
    store.check_writable()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pivotd-write-probe")]
    real_open = os.open

    def read_only(path, flags, *a):  # EROFS as a read-only mount gives (root ignores chmod)
        if "write-probe" in str(path):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_open(path, flags, *a)

    monkeypatch.setattr(os, "open", read_only)
    with pytest.raises(StateDirNotWritable, match=f"state_dir {tmp_path}: not writable") as e:
        store.check_writable()
    assert e.value.code == 103


def test_incomplete_report_folders_are_finished_or_marked(tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    done = rec(1, time=1_800_000_000, message="ok")
    finished = reports / report_folder_name(done["time"], done["job"], 1)
    killed = reports / report_folder_name(1_800_000_100, "pivot-calibration", 1)
    complete = reports / report_folder_name(1_799_000_000, "verify", 1)
    for folder in (finished, killed, complete):
        folder.mkdir(parents=True)
        (folder / "pose01_x.png").write_bytes(b"png")
    (complete / "summary.json").write_text('{"report": "kept"}\n')
    fixed = recover_incomplete_reports(reports, [done])
    assert sorted(fixed) == sorted([finished, killed])
    a = json.loads((finished / "summary.json").read_text())
    assert a["recovered"] is True and a["seq"] == 1 and a["files"] == ["pose01_x.png"]
    b = json.loads((killed / "summary.json").read_text())
    assert b["incomplete"] is True and b["code"] is None
    assert json.loads((complete / "summary.json").read_text()) == {"report": "kept"}
    assert recover_incomplete_reports(reports, [done]) == []  # idempotent


def test_report_summary_carries_the_uncertainty_and_survives_nan(tmp_path: Path) -> None:
    from pivotd.daemon.reports import write_report

    record = rec(7, time=1_800_000_000, tcp_mm=[0.1, 0.2, -120.0], tcp_u95_mm=0.0185,
                 tcp_sigma_mm=[0.0056, 0.0022, 0.0074], rms_mm=np.float64("nan"))
    folder = write_report(tmp_path / "reports", record)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["tcp_u95_mm"] == 0.0185
    assert summary["tcp_sigma_mm"] == [0.0056, 0.0022, 0.0074]
    assert summary["rms_mm"] is None
