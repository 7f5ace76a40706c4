"""`pivotd results`: the history as a table / JSON / CSV and the last good TCP per tool."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from pivotd.cli import main
from pivotd.daemon.persistence import ResultStore

T0 = 1_797_033_600  # 2026-12-12 00:00 UTC


def history(tmp_path: Path) -> Path:
    store = ResultStore(tmp_path)
    rows = [
        dict(seq=1, code=0, job="pivot-calibration", tool_id=1, tcp_mm=[0.1, 0.2, -120.0],
             rms_mm=0.001, time=T0),  # an old record: no u95
        dict(seq=2, code=0, job="pivot-calibration", tool_id=2, tcp_mm=[0.3, 0.0, -110.0],
             tcp_u95_mm=0.012, tcp_sigma_mm=[0.003, 0.003, 0.004], rms_mm=0.004,
             time=T0 + 86400),
        dict(seq=3, code=0, job="pivot-calibration", tool_id=1, tcp_mm=[0.11, 0.21, -120.1],
             tcp_u95_mm=0.015, rms_mm=0.00007, time=T0 + 2 * 86400),
        dict(seq=4, code=403, job="pivot-calibration", tool_id=1, tcp_mm=None,
             message="quality gate: 95 % bound 80 um above 50 um", time=T0 + 3 * 86400),
        dict(seq=5, code=0, job="verify", tool_id=1, tcp_mm=None, rms_mm=0.002,
             time=T0 + 4 * 86400),
    ]
    for r in rows:
        store.append(r)
    with open(store.results_path, "ab") as f:
        f.write(b'{"seq": 6, "tool')  # a torn line: skipped, not repaired by a reader
    return tmp_path


def run(capsys, *argv: str) -> tuple[int, str]:
    code = main(["results", *argv])
    return code, capsys.readouterr().out


def test_table_shows_every_record_and_the_last_good_tcp(tmp_path: Path, capsys) -> None:
    state = history(tmp_path)
    size = (state / "results.jsonl").stat().st_size
    code, out = run(capsys, "--state-dir", str(state))
    assert code == 0
    lines = out.splitlines()
    assert lines[1].split()[:4] == ["time", "(UTC)", "id", "seq"]
    assert "u95 um  RMS um" in lines[1]
    row1 = next(line for line in lines if line.startswith("2026-12-12 00:00:00"))
    assert row1.split()[2:6] == ["1", "1", "pivot-calibration", "1"]  # id (its line), seq
    # micrometres where the figures are micrometres: 0.07 um, not "0.0001" mm
    row3 = next(line for line in lines if line.startswith("2026-12-14 00:00:00"))
    assert row3.split()[2:4] == ["3", "3"], row3
    assert row3.split()[-3:] == ["15.00", "0.07", "0"], row3
    assert "n/a" in out  # u95 where it exists, n/a otherwise
    assert "403" in out and "quality gate" in out
    assert ("tool 1: (0.1100, 0.2100, -120.1000) mm, u95 15.00 um, pivot-calibration id "
            "3, seq 3") in out  # seq 3, not 4/5
    assert "tool 2: (0.3000, 0.0000, -110.0000) mm, u95 12.00 um" in out
    assert (state / "results.jsonl").stat().st_size == size  # read-only


def test_tool_and_since_filter_but_last_good_stays(tmp_path: Path, capsys) -> None:
    state = history(tmp_path)
    code, out = run(capsys, "--state-dir", str(state), "--tool", "1", "--since",
                    "2026-12-15", "--json")
    d = json.loads(out)
    assert [r["seq"] for r in d["records"]] == [4, 5]
    assert d["last_good"]["1"]["seq"] == 3 and list(d["last_good"]) == ["1"]


def test_csv(tmp_path: Path, capsys) -> None:
    state = history(tmp_path)
    code, out = run(capsys, "--state-dir", str(state), "--csv")
    rows = list(csv.DictReader(io.StringIO(out)))
    assert [r["seq"] for r in rows] == ["1", "2", "3", "4", "5"]
    assert [r["last_good"] for r in rows] == ["0", "1", "1", "0", "0"]
    assert rows[2]["tcp_u95_mm"] == "0.015" and rows[0]["tcp_u95_mm"] == ""
    assert rows[2]["id"] == "3" and rows[0]["id"] == "1"


def test_bad_date_and_missing_state_dir_are_one_line_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["results", "--state-dir", str(tmp_path), "--since", "yesterday"]) == 2
    assert "--since 'yesterday': not a date" in capsys.readouterr().err
    assert main(["results", "--state-dir", str(tmp_path / "none")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("text, expected", [("2026-12-12", T0), ("2026-12-12T01:00", T0 + 3600),
                                            (str(T0), T0)])
def test_since_formats(text: str, expected: float) -> None:
    from pivotd.commands.results import parse_since

    assert parse_since(text) == expected


def test_an_empty_default_history_names_the_newest_demos(tmp_path: Path, capsys,
                                                          monkeypatch) -> None:
    """After `pivotd demo`, a bare `pivotd results` reads the daemon's default state dir,
    which is empty: it says where the demo's history is instead of only "(no records)"."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    default_state = tmp_path / "xdg" / "pivotd"
    old = default_state / "demo" / "20261224-070000" / "state"
    new = default_state / "demo" / "20261224-080000" / "state"
    for d in (old, new):
        d.mkdir(parents=True)
    import os

    os.utime(old.parent, (1, 1))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    code, out = run(capsys)
    assert code == 0
    assert "(no records)" in out
    assert out.strip().splitlines()[-1] == (
        f"(pivotd demo keeps its own history; the newest: pivotd results --state-dir {new})")
    code, out = run(capsys, "--state-dir", str(new))
    assert "pivotd demo keeps" not in out


def test_tool_health_column_summary_and_csv(tmp_path: Path, capsys) -> None:
    store = ResultStore(tmp_path)
    health = {"tip_radius_um": 499.2, "tip_radius_u95_um": 0.5, "out_of_roundness_um": 12.0,
              "out_of_roundness_u95_um": 0.2, "ball_offset_um": 2.0, "ball_offset_u95_um": 0.1,
              "stem_angle_deg": 0.01, "stem_angle_u95_deg": 0.03,
              "change_since_first": {"tip_radius_um": {"change": -0.8, "u95": 0.7}},
              "verdict": {"in_spec": False, "code": 420,
                          "message": "tool out of specification: out-of-roundness 12.0 um > 5 um",
                          "out": [{"figure": "out_of_roundness_um", "limit": 5.0}]}}
    store.append(dict(seq=1, code=0, job="pivot-calibration", tool_id=1,
                      tcp_mm=[0.1, 0.2, -120.0], time=T0, health=health))
    store.append(dict(seq=2, code=0, job="verify", tool_id=1, tcp_mm=None, time=T0 + 10))
    rc, out = run(capsys, "--state-dir", str(tmp_path))
    assert rc == 0
    assert "tool health" in out.splitlines()[1]
    assert "OUT 420 (out_of_roundness)" in out
    assert ("tool 1: tip radius 499.20 +- 0.50 um (change -0.80); out-of-roundness 12.00 "
            "+- 0.20 um") in out
    assert "out-of-roundness 12.0 um > 5 um" in out
    rc, out = run(capsys, "--state-dir", str(tmp_path), "--csv")
    rows = list(csv.DictReader(io.StringIO(out)))
    assert rows[0]["health_code"] == "420" and rows[0]["out_of_roundness_um"] == "12.0"
    assert rows[1]["health_code"] == "" and rows[1]["tip_radius_um"] == ""
