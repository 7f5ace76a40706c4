"""Crash benchmark: kill -9 at random moments of real calibrations, restart, count what is lost.

    .venv/bin/python benchmarks/crash.py [--kills 100] [--seed 3] [--max-delay 10] [--json]

One `pivotd run` process with the whole simulated cell in process (robot and cameras ``sim``,
config/scenes/fast.yaml with 1024 x 1024 frames: real pivot calibrations, 8 poses, every image
rendered and measured),
a state dir and a report dir that persist across restarts. A PLC client (pivotd.plc.client,
in this process) runs pivot calibrations of tool 1 back to back (Reset or Clear + Reset, Start,
wait DONE_SEQ) and polls the result block every 20 ms, noting every (RESULT_SEQ, RESULT_CODE,
RESULT_TIME) it sees (the identity of a result: sequence numbers start again at a restart).
At a random moment (uniform in 0..``--max-delay`` s after the daemon is ready; by default
``--delay-factor`` 1.2 times the measured duration of one calibration) the
daemon's process group gets SIGKILL, then it is started again on the same state dir; that is
one kill. Each restart is checked:

* results the PLC saw that are missing from the history (seq + code of a record): target 0;
* torn or invalid records: lines of results.jsonl that are not one JSON object (after the
  restart's own repair, which moves a torn last line to results.jsonl.torn; the repaired
  lines are counted separately: a kill during an append is expected to leave one);
* incomplete reports: report folders without summary.json after the restart (the daemon
  finishes or marks them at start-up): target 0.

The PLC's view after a restart is checked too: its result block shows the newest stored record.
Exit status 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pivotd.plc import client as plc  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_scene(folder: Path) -> Path:
    """config/scenes/fast.yaml with 1024 x 1024 frames (a real calibration, quicker)."""
    data = yaml.safe_load((REPO / "config" / "scenes" / "fast.yaml").read_text())
    for view in ("x", "y"):
        data.setdefault("cameras", {}).setdefault(view, {}).update(width_px=1024,
                                                                   height_px=1024)
    path = folder / "scene.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def write_config(folder: Path, port: int) -> Path:
    config = {
        "plc": {"host": "127.0.0.1", "port": port},
        "robot": {"driver": "sim"},
        "cameras": {"x": {"driver": "sim"}, "y": {"driver": "sim"}},
        "sim": {"scene": str(write_scene(folder))},
        "tools": {1: {"name": "stylus 1 mm", "nominal_tcp_mm": [0.0, 0.0, -120.0]}},
        "state_dir": str(folder / "state"),
        "report_dir": str(folder / "reports"),
        "logging": {"level": "INFO"},
    }
    path = folder / "pivotd.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def start_daemon(config: Path, folder: Path, n: int) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("NOTIFY_SOCKET", None)
    err = open(folder / f"daemon{n:03d}.err", "wb")  # noqa: SIM115 - owned by the process
    return subprocess.Popen([sys.executable, "-m", "pivotd", "run", "--config", str(config)],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=err,
                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)


def wait_ready(folder: Path, n: int, proc: subprocess.Popen[bytes], timeout: float = 90.0
               ) -> None:
    path = folder / f"daemon{n:03d}.err"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if re.search(r"ready: PLC server on", path.read_text(errors="replace")):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"daemon exited {proc.returncode}:\n{path.read_text()[-3000:]}")
        time.sleep(0.05)
    raise RuntimeError(f"daemon not ready:\n{path.read_text()[-3000:]}")


def kill9(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


async def drive(port: int, seen: set[tuple[int, int, int]], stop_at: float) -> int:
    """Calibrate back to back until ``stop_at`` (monotonic); note every result seen."""
    started = 0
    try:
        async with plc.PlcClient("127.0.0.1", port, timeout_s=1.0) as client:
            while time.monotonic() < stop_at:
                status = await client.read_status()
                if status.state in (plc.ABORTED, plc.STOPPED, plc.COMPLETE):
                    if status.state == plc.ABORTED:
                        await client.clear()
                    await client.reset()
                seq = await client.start(plc.JOB_PIVOT, 1)
                started += 1
                while time.monotonic() < stop_at:
                    result = await client.read_result()
                    if result.seq:
                        seen.add((result.seq, result.code, result.time))
                    status = await client.read_status()
                    if status.done_seq == seq:
                        result = await client.read_result()
                        seen.add((result.seq, result.code, result.time))
                        break
                    await asyncio.sleep(0.02)
    except (TimeoutError, plc.PlcClientError, OSError):
        pass  # the daemon was killed under us
    return started


async def one_job(port: int) -> float:
    """Wall time of one calibration (the kill moments are spread over it)."""
    async with plc.PlcClient("127.0.0.1", port) as client:
        started = time.monotonic()
        await client.run_job(plc.JOB_PIVOT, 1, timeout_s=300)
        return time.monotonic() - started


async def plc_view(port: int) -> plc.PlcResult:
    async with plc.PlcClient("127.0.0.1", port, timeout_s=2.0) as client:
        return await client.read_result()


def check_state(folder: Path) -> dict[str, Any]:
    history = folder / "state" / "results.jsonl"
    records, invalid = [], 0
    if history.exists():
        for line in history.read_bytes().splitlines(keepends=True):
            try:
                record = json.loads(line)
                ok = isinstance(record, dict) and line.endswith(b"\n")
            except (json.JSONDecodeError, UnicodeDecodeError):
                ok = False
            if ok:
                records.append(record)
            else:
                invalid += 1
    torn_file = folder / "state" / "results.jsonl.torn"
    torn = len(torn_file.read_bytes().splitlines()) if torn_file.exists() else 0
    reports = folder / "reports"
    folders = [p for p in reports.iterdir() if p.is_dir()] if reports.exists() else []
    incomplete = [p.name for p in folders if not (p / "summary.json").exists()]
    marked = sum(1 for p in folders if (p / "summary.json").exists()
                 and json.loads((p / "summary.json").read_text()).get("incomplete"))
    recovered = sum(1 for p in folders if (p / "summary.json").exists()
                    and json.loads((p / "summary.json").read_text()).get("recovered"))
    return {"records": records, "invalid": invalid, "torn_repaired": torn,
            "reports": len(folders), "incomplete_reports": incomplete,
            "reports_marked_incomplete": marked, "reports_recovered": recovered}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=100)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--max-delay", type=float, default=0.0,
                        help="kill at a uniform random moment 0..S s after ready (default: "
                             "the measured duration of one calibration, so the kills cover "
                             "every phase of a job: moves, grabs, solve, store, report)")
    parser.add_argument("--delay-factor", type=float, default=1.2,
                        help="without --max-delay: kill within this many calibration "
                             "durations after ready (default 1.2: some kills after a finished "
                             "job, so the PLC has results to lose)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    folder = Path(tempfile.mkdtemp(prefix="pivotd-crash-"))
    port = free_port()
    config = write_config(folder, port)
    seen: set[tuple[int, int, int]] = set()
    missing_total: set[tuple[int, int, int]] = set()
    mismatched_plc = 0
    started_jobs = 0
    t0 = time.monotonic()
    proc = start_daemon(config, folder, 0)
    wait_ready(folder, 0, proc)
    job_s = asyncio.run(one_job(port))
    max_delay = args.max_delay or args.delay_factor * job_s
    print(f"one calibration: {job_s:.1f} s wall; kills at 0..{max_delay:.1f} s after ready",
          flush=True)
    for n in range(1, args.kills + 1):
        delay = rng.uniform(0.0, max_delay)
        started_jobs += asyncio.run(drive(port, seen, time.monotonic() + delay))
        kill9(proc)
        proc = start_daemon(config, folder, n)
        wait_ready(folder, n, proc)
        state = check_state(folder)
        # a result's identity: (RESULT_SEQ, RESULT_CODE, RESULT_TIME) - the sequence numbers
        # start again after each restart, so seq alone repeats
        stored = {(r.get("seq"), r.get("code"), r.get("time")) for r in state["records"]}
        missing = {s for s in seen if s not in stored}
        missing_total |= missing
        view = asyncio.run(plc_view(port))
        newest = max(state["records"], key=lambda r: (r.get("time", 0), r.get("seq", 0)),
                     default=None)
        if newest is not None and (view.seq, view.code, view.time) != (
                newest.get("seq"), newest.get("code"), newest.get("time")):
            mismatched_plc += 1
        print(f"kill {n:3d} at {delay:5.2f} s: {len(state['records']):3d} records, "
              f"{len(seen):3d} results seen by the PLC, missing {len(missing)}, invalid "
              f"{state['invalid']}, torn repaired {state['torn_repaired']}, incomplete "
              f"reports {len(state['incomplete_reports'])}", flush=True)
    kill9(proc)
    state = check_state(folder)
    elapsed = time.monotonic() - t0
    summary = {
        "kills": args.kills, "jobs_started": started_jobs, "results_seen_by_plc": len(seen),
        "records": len(state["records"]),
        "good_records": sum(1 for r in state["records"] if r.get("code") == 0),
        "missing_from_history": len(missing_total), "missing": sorted(missing_total),
        "invalid_records": state["invalid"], "torn_lines_repaired": state["torn_repaired"],
        "incomplete_reports": len(state["incomplete_reports"]),
        "reports": state["reports"], "reports_marked_incomplete":
            state["reports_marked_incomplete"], "reports_recovered": state["reports_recovered"],
        "plc_view_mismatches": mismatched_plc, "elapsed_s": round(elapsed, 1),
        "calibration_s": round(job_s, 1), "max_delay_s": round(max_delay, 1),
        "folder": str(folder),
    }
    met = (summary["missing_from_history"] == 0 and summary["invalid_records"] == 0
           and summary["incomplete_reports"] == 0 and mismatched_plc == 0)
    print()
    for key, value in summary.items():
        if key != "missing":
            print(f"{key:>26}: {value}")
    print(f"\ntargets {'met' if met else 'MISSED'} (0 missing, 0 invalid, 0 incomplete "
          "reports, PLC shows the newest record)")
    if args.json:
        print(json.dumps(summary))
    if not args.keep:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
