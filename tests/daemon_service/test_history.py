"""The results history's index: unique ids, the last N read backwards, the last / last good per
tool without reading the history, an existing history taken over without loss, a stale or
foreign index caught."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pivotd.cli import main
from pivotd.daemon import history as hist
from pivotd.daemon.history import INDEX_FILE, HistoryReader
from pivotd.daemon.persistence import ResultStore

T0 = 1_797_033_600


def legacy_line(i: int, tool: int, code: int, pad: int = 0) -> bytes:
    """A record as written before ids existed (no "id")."""
    record = {"seq": i % 65536, "tool_id": tool, "job_id": 1 + i % 2,
              "job": "pivot-calibration" if i % 2 == 0 else "verify", "code": code,
              "time": T0 + i, "tcp_mm": [0.1, 0.2, -120.0 + i * 1e-6] if i % 2 == 0 else None}
    if pad:
        record["details"] = {"pad": "x" * pad}
    return (json.dumps(record) + "\n").encode()


def oracle(lines: list[bytes]) -> tuple[dict, dict, dict]:
    """(last, last code 0, last good) per tool, by walking the lines (file order = time)."""
    last, ok, good = {}, {}, {}
    for n, line in enumerate(lines, 1):
        try:
            r = json.loads(line)
        except ValueError:
            continue
        last[r["tool_id"]] = n
        if r["code"] == 0:
            ok[r["tool_id"]] = n
            if r["tcp_mm"]:
                good[r["tool_id"]] = n
    return last, ok, good


def ids(per_tool: dict) -> dict:
    return {t: r["id"] for t, r in per_tool.items()}


def read_bytes(fn) -> int:  # noqa: ANN001
    before = hist.READ_STATS["bytes"]
    fn()
    return hist.READ_STATS["bytes"] - before


@pytest.mark.slow
def test_100000_jobs_cost_what_10_do(tmp_path: Path) -> None:
    """A 100 000-record history written before ids and the index: the first start reads it
    once (the migration: ids by position, nothing rewritten); after that opening the store,
    the last result, the last good TCP per tool and the last 10 records read the same few
    bytes as with 10 records."""
    costs = {}
    for n in (10, 100_000):
        state = tmp_path / str(n)
        state.mkdir()
        lines = [legacy_line(i, 1 + i % 3, 0 if i % 7 else 403) for i in range(n)]
        (state / "results.jsonl").write_bytes(b"".join(lines))
        store = ResultStore(state)  # the first start: one full read, index written
        assert store.records_read == n and (state / INDEX_FILE).exists()
        assert (state / "results.jsonl").read_bytes() == b"".join(lines)  # no rewrite
        last, ok, good = oracle(lines)
        opened: list[ResultStore] = []
        costs[n] = {
            "open": read_bytes(lambda s=state, o=opened: o.append(ResultStore(s))),
            "last 10": read_bytes(lambda o=opened: o[0].last(10)),
        }
        again = opened[0]
        assert again.records_read == n
        assert ids(again.last_results()) == last
        assert ids(again.last_ok_results()) == ok
        assert ids(again.last_good_results()) == good
        assert [r["id"] for r in again.last(10)] == list(range(n - 9, n + 1))
        assert [r["time"] for r in again.last(3)] == [T0 + n - 3, T0 + n - 2, T0 + n - 1]
        new = again.append({"tool_id": 2, "seq": 1, "job_id": 1, "code": 0, "time": T0 + n,
                            "tcp_mm": [0.0, 0.0, -1.0]})
        assert new["id"] == n + 1
        costs[n]["open after an append"] = read_bytes(lambda s=state: ResultStore(s))
        assert ResultStore(state).last_good_results()[2]["id"] == n + 1
    assert costs[10]["open"] == costs[100_000]["open"] == 0
    assert costs[100_000]["open after an append"] == costs[10]["open after an append"] == 0
    # the last 10: one 64 kB block from the end, whatever the length
    assert costs[10]["last 10"] <= costs[100_000]["last 10"] <= hist.BLOCK


def test_existing_history_gets_ids_without_loss_and_new_records_continue(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = [legacy_line(0, 1, 0), b"GARBAGE\n", legacy_line(2, 1, 403), b"\n",
             legacy_line(4, 2, 0)]
    path = tmp_path / "results.jsonl"
    path.write_bytes(b"".join(lines))
    store = ResultStore(tmp_path)
    assert path.read_bytes() == b"".join(lines)
    assert [r["id"] for r in store.records()] == [1, 3, 5]  # line numbers
    assert [r["id"] for r in store.newest_first()] == [5, 3, 1]
    added = store.append({"tool_id": 1, "seq": 9, "code": 0, "time": T0 + 9})
    assert added["id"] == 6
    assert json.loads(path.read_bytes().splitlines()[-1])["id"] == 6
    every = [r["id"] for r in ResultStore(tmp_path).records()]
    assert every == [1, 3, 5, 6] and len(set(every)) == 4
    assert main(["results", "--state-dir", str(tmp_path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in shown["records"]] == [1, 3, 5, 6]
    assert shown["last_good"]["1"]["id"] == 1 and shown["last_good"]["2"]["id"] == 5


def test_stale_index_is_caught_up_and_a_foreign_one_rebuilt(tmp_path: Path) -> None:
    store = ResultStore(tmp_path)
    for i in range(5):
        store.append({"tool_id": 1, "seq": i, "code": 0, "time": T0 + i,
                      "tcp_mm": [float(i), 0.0, 0.0]})
    index = (tmp_path / INDEX_FILE).read_bytes()
    # an older daemon (or a crash before the index write) appended two more records
    with open(tmp_path / "results.jsonl", "ab") as f:
        f.write(legacy_line(100, 1, 0) + legacy_line(102, 3, 0))
    (tmp_path / INDEX_FILE).write_bytes(index)
    reopened = ResultStore(tmp_path)
    assert reopened.records_read == 7
    assert ids(reopened.last_results()) == {1: 6, 3: 7}
    # the file replaced by another, longer history (restored from elsewhere): the bytes the
    # index covered differ (CRC of its last 4 kB), so it is rebuilt, not caught up
    path = tmp_path / "results.jsonl"
    path.write_bytes(b"".join(legacy_line(i, 4, 0) for i in range(40)))
    rebuilt = ResultStore(tmp_path)
    assert rebuilt.records_read == 40 and ids(rebuilt.last_results()) == {4: 40}
    assert read_bytes(lambda: ResultStore(tmp_path)) == 0  # and saved


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(st.one_of(
    st.tuples(st.integers(1, 3), st.integers(0, 300)).map(
        lambda t: legacy_line(t[1], t[0], 0, pad=t[1])),
    st.sampled_from([b"\n", b"GARBAGE\n", b"[1, 2]\n"])), max_size=25),
    block=st.integers(1, 200))
def test_backward_reader_matches_the_forward_one(tmp_path_factory: pytest.TempPathFactory,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 lines: list[bytes], block: int) -> None:
    """Newest first, whatever the block size and line lengths: exactly the forward records
    reversed, ids the line numbers (the oracle: enumerate over the lines)."""
    monkeypatch.setattr(hist, "BLOCK", block)
    state = tmp_path_factory.mktemp("h")
    path = state / "results.jsonl"
    path.write_bytes(b"".join(lines))
    reader = HistoryReader(state, path)
    expected = []
    for n, line in enumerate(lines, 1):
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict):
            expected.append((n, r["seq"]))
    got = [(r["id"], r["seq"]) for r in reader.newest_first()]
    assert got == expected[::-1]
    assert [(r["id"], r["seq"]) for r in reader.last(3)] == expected[-3:]


def test_results_last_and_since_read_backwards(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "results.jsonl"
    path.write_bytes(b"".join(legacy_line(i, 1 + i % 2, 0) for i in range(50)))
    ResultStore(tmp_path)
    assert main(["results", "--state-dir", str(tmp_path), "--json", "--last", "3",
                 "--tool", "2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in doc["records"]] == [46, 48, 50]
    assert main(["results", "--state-dir", str(tmp_path), "--json", "--since",
                 str(T0 + 45)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in doc["records"]] == [46, 47, 48, 49, 50]
    assert {t: r["id"] for t, r in doc["last_good"].items()} == {"1": 49}  # 2: verify only
    assert main(["results", "--state-dir", str(tmp_path), "--last", "-1"]) == 2
