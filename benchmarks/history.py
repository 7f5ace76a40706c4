"""Benchmark: the results history's cost after 10 and after N jobs (default 100 000).

A synthetic history of N records of the size a pivot calibration writes (~10 kB with its
per-pose details) is written as an older version left it (no ids, no index); then, for 10
records (the baseline, measured in the same run) and for N:

- the first start (ResultStore opened: the whole history read once to build the index);
- a start after that (the daemon's start-up: ResultStore opened);
- the last result and the last good TCP per tool (``pivotd status``'s read, HistoryReader);
- the last 10 records (``pivotd results --last 10``);

each as wall time (median of 5) and bytes of results.jsonl read. Target: everything but the
first start costs the same after N jobs as after 10 (ratio <= 2, and a few kB).

Run: .venv/bin/python benchmarks/history.py [--records 100000] [--record-kb 10]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pivotd.daemon import history as hist  # noqa: E402
from pivotd.daemon.persistence import ResultStore  # noqa: E402

T0 = 1_797_033_600


def write_history(state: Path, n: int, record_kb: float) -> None:
    pad = "x" * int(record_kb * 1000)
    with open(state / "results.jsonl", "w") as f:
        for i in range(n):
            f.write(json.dumps({"seq": i % 65536 + 1, "tool_id": 1 + i % 3, "job_id": 1,
                                "job": "pivot-calibration", "code": 0 if i % 9 else 403,
                                "time": T0 + 60 * i, "tcp_mm": [0.23, -0.17, -120.62],
                                "rms_mm": 0.0001, "details": {"poses": pad}}) + "\n")


def measure(fn: Callable[[], Any], repeat: int = 5) -> tuple[float, int]:
    """(median wall ms, bytes of the history read per call)."""
    times, reads = [], []
    for _ in range(repeat):
        before = hist.READ_STATS["bytes"]
        started = time.perf_counter()
        fn()
        times.append((time.perf_counter() - started) * 1000.0)
        reads.append(hist.READ_STATS["bytes"] - before)
    return statistics.median(times), max(reads)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=100_000)
    parser.add_argument("--record-kb", type=float, default=10.0)
    args = parser.parse_args()
    rows: dict[int, dict[str, tuple[float, int]]] = {}
    with tempfile.TemporaryDirectory(prefix="pivotd-bench-history-") as tmp:
        for n in (10, args.records):
            state = Path(tmp) / str(n)
            state.mkdir()
            write_history(state, n, args.record_kb)
            size = (state / "results.jsonl").stat().st_size
            row = rows[n] = {}
            row["first start (index built)"] = measure(lambda s=state: ResultStore(s), 1)
            row["start"] = measure(lambda s=state: ResultStore(s))
            path = state / "results.jsonl"
            row["last + last good per tool"] = measure(
                lambda s=state, p=path: hist.HistoryReader(s, p).index.good_per_tool())
            store = ResultStore(state)
            row["last 10 records"] = measure(lambda st=store: st.last(10))
            print(f"{n} records, {size / 1e6:.1f} MB:")
            for name, (ms, read) in row.items():
                print(f"  {name:28s} {ms:9.2f} ms  {read / 1e3:10.1f} kB read")
    print(f"\nratio {args.records} records / 10 records (target <= 2 except the first start):")
    ok = True
    for name in rows[10]:
        base, big = rows[10][name][0], rows[args.records][name][0]
        ratio = big / base if base > 0 else float("inf")
        target = name.startswith("first")
        ok &= target or ratio <= 2.0 or big < 1.0  # under 1 ms is noise on this machine
        print(f"  {name:28s} {ratio:8.2f}x")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
