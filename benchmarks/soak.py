"""Soak: months of a cell fast-forwarded - N pivot calibrations back to back over the PLC port,
with robot and camera faults sprinkled in; does anything grow?

The daemon (pivotd.daemon.service.Service, in this process, as `pivotd demo` runs it) drives
the simulated cell through the real interfaces: the robot controller on Modbus TCP (the robot
register map), the cameras rendered in the sim's render processes, a PLC client on the PLC
port (Reset, Start, wait for DONE_SEQ, Clear + Reset after a failure). The cell's clock runs
``--time-scale`` times faster than real time (the scene's fast clock: moves, settling and
time-outs are simulated seconds), on ``config/scenes/fast.yaml`` with ``--frame-px`` square
frames. Every ``--fault-every``-th job gets one fault, in turn: e-stop during a move,
controller fault, camera disconnect, camera time-out, a blank frame; the next job must work.

Retention is set small (``--keep-reports``, ``--keep-mb``) so that it works during the run.

Sampled after every job: RSS (MB = 2^20 B) of the daemon process plus its worker processes
(the sim's render processes counted apart), open file descriptors (daemon + workers), threads
of the daemon process, the log's size, the disk use of the report folders and of the state dir
(the history grows ~10 kB a job by design: it is never rotated). Reported: the least-squares
slope of each after the warm-up (the first ``--warm-up`` fraction of the jobs), per 1000 jobs,
and the checks:

* every result the PLC saw (RESULT_SEQ, RESULT_CODE, TCP) is in the history, once, with the
  same code and TCP; no torn line (results.jsonl.torn absent, every line a JSON object);
* the report folders within ``reports.keep`` at the end;
* RSS and USS (the pages only the process maps: Private_Clean + Private_Dirty) slope <= 20
  MB per 1000 jobs after warm-up (noise: the allocator keeps freed pages; judged from 100
  jobs after the warm-up on), fds and threads slope ~0 (|slope| < 1 per 1000 jobs). PSS is
  printed but not judged: it splits each library page among the processes that map it, so
  the daemon group's PSS moves by tens of MB when the set of processes mapping those pages
  changes (the transient report worker, the sim's render processes counted apart), with no
  process's own memory changing (a 1000-job run: PSS samples alternating between ~540 and
  ~590 MB over jobs 150-300 while RSS stayed flat).

Run: .venv/bin/python benchmarks/soak.py [--jobs 1000] [--time-scale 50] [--frame-px 1024]
A quick look: --jobs 30. Exit 1 when a check fails.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MB = float(1 << 20)
RSS_SLOPE_LIMIT_MB = 20.0  # per 1000 jobs
COUNT_SLOPE_LIMIT = 1.0  # fds, threads per 1000 jobs
#: fewer jobs after the warm-up than this: the RSS slope is the allocator settling, not judged
MIN_SLOPE_JOBS = 100
FAULTS = ("estop", "robot fault 31", "camera x disconnect", "camera y timeout",
          "camera x blank")


# --- /proc ----------------------------------------------------------------------------------
def children(pid: int) -> list[int]:
    """Every descendant of ``pid``."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{t}/children").read_text().split()
            except OSError:
                continue
            for k in kids:
                out.append(int(k))
                todo.append(int(k))
    return out


def status_field(pid: int, name: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(name + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _rollup(pid: int) -> dict[str, int]:
    out: dict[str, int] = {}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            name, _, rest = line.partition(":")
            parts = rest.split()
            if len(parts) == 2 and parts[1] == "kB":
                out[name] = int(parts[0])
    except OSError:
        pass
    return out


def pss_kb(pid: int) -> int:
    return _rollup(pid).get("Pss", 0)


def uss_kb(pid: int) -> int:
    """Unique set size: the pages only this process maps (what a leak grows)."""
    rollup = _rollup(pid)
    return rollup.get("Private_Clean", 0) + rollup.get("Private_Dirty", 0)


def fd_count(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def tree_size(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def slope_per_1000(ys: list[float]) -> float:
    n = len(ys)
    if n < 2:
        return 0.0
    xs = range(n)
    mx, my = (n - 1) / 2.0, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    return 1000.0 * sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


# --- the cell -------------------------------------------------------------------------------
def write_scene(folder: Path, time_scale: float, frame_px: int) -> Path:
    scene = yaml.safe_load((REPO / "config" / "scenes" / "fast.yaml").read_text())
    scene["time_scale"] = time_scale
    for view in ("x", "y"):
        scene.setdefault("cameras", {}).setdefault(view, {}).update(width_px=frame_px,
                                                                    height_px=frame_px)
    path = folder / "scene.yaml"
    path.write_text(yaml.safe_dump(scene, sort_keys=False))
    return path


def inject(kind: str, cell: Any) -> None:
    """Arm one fault for the job about to start: at its 2nd robot move (robot faults) or at
    the next grab (camera faults)."""
    from pivotd.drivers.sim.scene import CameraFault

    if kind.startswith("camera"):
        _, view, what = kind.split()
        cell.set_camera_faults([CameraFault(kind=what, camera=view, from_grab=1, grabs=1)])
        return
    controller = cell.controller
    seen: list[int] = []

    def observer(number: int, start: Any, goal: Any) -> None:
        seen.append(number)
        if len(seen) == 2:
            if kind == "estop":
                controller.trigger_estop()
            else:
                controller.trigger_fault(31)
            controller.move_observers.remove(observer)

    controller.move_observers.append(observer)


async def soak(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    from pivotd.commands.demo import _devices_on, _ready_notifier
    from pivotd.config import default_config_path, load_config
    from pivotd.daemon import service as service_module
    from pivotd.daemon.logs import setup_logging
    from pivotd.drivers.sim.scene import load_scene
    from pivotd.drivers.sim.world import SimCell
    from pivotd.plc import client as plc
    from pivotd.plc.client import PlcClient

    scene_path = write_scene(folder, args.time_scale, args.frame_px)
    scene = load_scene(scene_path)
    cell = SimCell(scene, source=scene_path)
    # the simulated controller's move log (the safety oracle's record, ~0.85 kB a move, kept
    # up to 100 000 moves) lives in this process beside the daemon: a soak does not judge
    # the moves, so it keeps the last 1 000 and the daemon's own memory is what grows or not
    # (tracemalloc over 100 jobs: the log was half of the "daemon alone" slope)
    cell.controller.move_log_limit = 1000
    endpoint = await cell.start_robot_tcp("127.0.0.1", 0)
    state, reports = folder / "state", folder / "reports"
    config = load_config(default_config_path(), [
        f"robot={{driver: modbus-tcp, host: 127.0.0.1, port: {endpoint.port}}}",
        "plc.host=127.0.0.1", "plc.port=0", "http.port=0",
        f"sim.scene={json.dumps(str(scene_path))}",
        f"state_dir={json.dumps(str(state))}", f"report_dir={json.dumps(str(reports))}",
        "logging.level=INFO",
        f"reports.keep={{count: {args.keep_reports}, total_mb: {args.keep_mb}, "
        "age_days: null}", "reports.min_free_mb=100",
    ])
    cell.start_render_workers()
    sim_pids = set(children(os.getpid()))
    log_path = folder / "daemon.log"
    log_file = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 - closed at the end
    setup_logging(config.logging.level, stream=log_file)
    notifier = _ready_notifier()
    service = service_module.Service(config, notifier=notifier, device_opener=_devices_on(cell))
    run_task = asyncio.create_task(service.run())
    await asyncio.wait_for(notifier.ready_event.wait(), 120)
    assert service.plc is not None
    samples: list[dict[str, float]] = []
    seen: list[dict[str, Any]] = []
    failures: dict[int, int] = {}
    faults_done: list[str] = []
    started = time.monotonic()
    try:
        async with PlcClient("127.0.0.1", service.plc.port) as client:
            await client.check_map()
            for job in range(1, args.jobs + 1):
                if args.max_minutes and time.monotonic() - started > 60.0 * args.max_minutes:
                    print(f"--max-minutes {args.max_minutes:g} reached after {job - 1} jobs",
                          flush=True)
                    break
                status = await client.read_status()
                if status.state == plc.ABORTED:
                    await client.clear()
                await client.reset()
                fault = None
                if args.fault_every and job % args.fault_every == 0:
                    fault = FAULTS[(job // args.fault_every - 1) % len(FAULTS)]
                    inject(fault, cell)
                    faults_done.append(fault)
                seq = await client.start(plc.JOB_PIVOT, 1)
                result = await client.wait_done(seq, timeout_s=300, check=False)
                if fault is not None and fault.startswith("camera"):
                    cell.set_camera_faults([])
                if fault in ("estop", "robot fault 31"):
                    for observer in list(cell.controller.move_observers):
                        if getattr(observer, "__name__", "") == "observer":
                            cell.controller.move_observers.remove(observer)
                seen.append({"seq": result.seq, "code": result.code, "tool": result.tool_id,
                             "tcp": list(result.tcp_mm), "fault": fault})
                if result.code:
                    failures[result.code] = failures.get(result.code, 0) + 1
                pid = os.getpid()
                workers = [p for p in children(pid) if p not in sim_pids]
                sample = {
                    "rss_mb": (status_field(pid, "VmRSS")
                               + sum(status_field(p, "VmRSS") for p in workers)) / 1024.0,
                    "pss_mb": (pss_kb(pid) + sum(pss_kb(p) for p in workers)) / 1024.0,
                    "uss_mb": (uss_kb(pid) + sum(uss_kb(p) for p in workers)) / 1024.0,
                    "daemon_rss_mb": status_field(pid, "VmRSS") / 1024.0,
                    "sim_rss_mb": sum(status_field(p, "VmRSS") for p in sim_pids) / 1024.0,
                    "fds": fd_count(pid) + sum(fd_count(p) for p in workers),
                    "threads": status_field(pid, "Threads"),
                    "py_threads": threading.active_count(),
                    "log_bytes": log_path.stat().st_size,
                    "reports_bytes": tree_size(reports),
                    "reports": sum(1 for p in reports.iterdir() if p.is_dir())
                    if reports.exists() else 0,
                    "state_bytes": tree_size(state) - (tree_size(reports)
                                                       if reports.is_relative_to(state) else 0),
                    "wall_s": time.monotonic() - started,
                }
                samples.append(sample)
                if job % max(1, args.jobs // 20) == 0 or job == args.jobs:
                    note = f" ({fault})" if fault else ""
                    print(f"job {job:5d}: code {result.code:3d}{note}"
                          f", RSS {sample['rss_mb']:.0f} MB (daemon {sample['daemon_rss_mb']:.0f}"
                          f", sim {sample['sim_rss_mb']:.0f}), fds {sample['fds']}, threads "
                          f"{sample['threads']}, reports {sample['reports']} "
                          f"{sample['reports_bytes'] / 1e6:.0f} MB, log "
                          f"{sample['log_bytes'] / 1e6:.1f} MB, {sample['wall_s']:.0f} s",
                          flush=True)
            status = await client.read_status()
            if status.state == plc.ABORTED:
                await client.clear()
            retention = service.retention.status() if service.retention else {}
    finally:
        service.request_stop()
        await run_task
        await cell.stop()
        log_file.close()
    return {"samples": samples, "seen": seen, "failures": failures, "faults": faults_done,
            "retention": retention, "state": state, "reports": reports, "config": config}


def check_history(state: Path, seen: list[dict[str, Any]]) -> tuple[int, int, int]:
    """(lost, torn, mismatched) results: every PLC-seen result found in the history by its
    seq, in order, with the same code and (float32) TCP."""
    lines = (state / "results.jsonl").read_bytes().split(b"\n")
    torn = int((state / "results.jsonl.torn").exists()) + int(lines[-1] != b"")
    records = []
    for line in lines[:-1]:
        try:
            record = json.loads(line)
        except ValueError:
            torn += 1
            continue
        records.append(record)
    lost = mismatched = 0
    at = 0
    for result in seen:
        while at < len(records) and records[at].get("seq") != result["seq"]:
            at += 1
        if at == len(records):
            lost += 1
            at = 0
            continue
        record = records[at]
        at += 1
        if record.get("code") != result["code"]:
            mismatched += 1
        elif result["code"] == 0:
            tcp = record.get("tcp_mm") or [math.nan] * 3
            if any(abs(a - b) > 1e-4 for a, b in zip(tcp, result["tcp"], strict=True)):
                mismatched += 1
    return lost, torn, mismatched


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=1000)
    parser.add_argument("--time-scale", type=float, default=50.0,
                        help="simulated seconds per real second (the scene's fast clock)")
    parser.add_argument("--frame-px", type=int, default=1024, help="square frame size, px")
    parser.add_argument("--fault-every", type=int, default=10,
                        help="every Nth job gets a fault (0: none)")
    parser.add_argument("--keep-reports", type=int, default=50)
    parser.add_argument("--keep-mb", type=float, default=60.0)
    parser.add_argument("--warm-up", type=float, default=0.2,
                        help="fraction of the jobs before the slopes are measured")
    parser.add_argument("--out", default=None, help="work folder (default: a new temp one)")
    parser.add_argument("--max-minutes", type=float, default=0.0,
                        help="stop after this long and report on the jobs done (0: no limit)")
    args = parser.parse_args()
    if args.jobs < 10:
        parser.error("--jobs must be >= 10")
    folder = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="pivotd-soak-"))
    folder.mkdir(parents=True, exist_ok=True)
    print(f"soak: {args.jobs} pivot calibrations, time x{args.time_scale:g}, "
          f"{args.frame_px} px frames, a fault every {args.fault_every} jobs, keep "
          f"{args.keep_reports} reports / {args.keep_mb:g} MB; folder {folder}", flush=True)
    logging.getLogger("pivotd").setLevel(logging.INFO)
    out = asyncio.run(soak(args, folder))
    samples = out["samples"]
    warm = max(2, int(len(samples) * args.warm_up))
    tail = samples[warm:]
    lost, torn, mismatched = check_history(out["state"], out["seen"])
    figures = {name: slope_per_1000([s[name] for s in tail])
               for name in ("rss_mb", "pss_mb", "uss_mb", "daemon_rss_mb", "sim_rss_mb", "fds",
                            "threads", "log_bytes", "reports_bytes", "state_bytes")}
    jobs = len(samples)
    wall = samples[-1]["wall_s"]
    keep = out["config"].reports.keep
    final = samples[-1]
    print(f"\n{jobs} jobs in {wall:.0f} s ({wall / jobs:.2f} s a job); failures by code "
          f"{dict(sorted(out['failures'].items())) or 'none'} ({len(out['faults'])} faults "
          "injected)")
    print(f"after warm-up (jobs {warm + 1}..{jobs}), slope per 1000 jobs:")
    print(f"  RSS daemon + workers {figures['rss_mb']:+8.1f} MB   (now {final['rss_mb']:.0f} "
          f"MB; daemon alone {final['daemon_rss_mb']:.0f} MB, {figures['daemon_rss_mb']:+.1f})")
    print(f"  USS daemon + workers {figures['uss_mb']:+8.1f} MB   (now {final['uss_mb']:.0f} MB)")
    print(f"  PSS daemon + workers {figures['pss_mb']:+8.1f} MB   (now {final['pss_mb']:.0f} MB; "
          "not judged, see the docstring)")
    print(f"  RSS sim renderers    {figures['sim_rss_mb']:+8.1f} MB   (now "
          f"{final['sim_rss_mb']:.0f} MB, counted apart)")
    print(f"  file descriptors     {figures['fds']:+8.2f}      (now {final['fds']})")
    print(f"  threads              {figures['threads']:+8.2f}      (now {final['threads']})")
    print(f"  log                  {figures['log_bytes'] / 1e6:+8.2f} MB   "
          f"({figures['log_bytes'] / 1000 / 1000:.1f} kB a job; now "
          f"{final['log_bytes'] / 1e6:.1f} MB)")
    print(f"  report folders       {figures['reports_bytes'] / 1e6:+8.2f} MB   (now "
          f"{final['reports']} folders, {final['reports_bytes'] / 1e6:.1f} MB; limit "
          f"{keep.count} / {keep.total_mb:g} MB)")
    print(f"  state dir (history)  {figures['state_bytes'] / 1e6:+8.2f} MB   "
          f"({figures['state_bytes'] / 1000 / 1000:.1f} kB a job, by design)")
    retention = out["retention"]
    print(f"retention: {retention.get('deleted_total', 0)} report folders deleted, "
          f"{retention.get('deleted_bytes_total', 0) / 1e6:.0f} MB")
    print(f"history: {len(out['seen'])} results seen by the PLC, {lost} lost, {torn} torn, "
          f"{mismatched} different")
    checks = {
        "0 lost, torn or different results": lost == torn == mismatched == 0,
        f"RSS and USS slope <= {RSS_SLOPE_LIMIT_MB:g} MB / 1000 jobs"
        + ("" if len(tail) >= MIN_SLOPE_JOBS else
           f" (not judged: {len(tail)} jobs after warm-up, < {MIN_SLOPE_JOBS})"):
            len(tail) < MIN_SLOPE_JOBS or (figures["rss_mb"] <= RSS_SLOPE_LIMIT_MB
                                           and figures["uss_mb"] <= RSS_SLOPE_LIMIT_MB),
        "fds and threads flat": abs(figures["fds"]) < COUNT_SLOPE_LIMIT
        and abs(figures["threads"]) < COUNT_SLOPE_LIMIT,
        "reports within reports.keep": final["reports"] <= keep.count
        and final["reports_bytes"] <= keep.total_mb * 1e6,
        "retention deleted reports": retention.get("deleted_total", 0) > 0
        or jobs <= keep.count,
    }
    for name, ok in checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    (folder / "soak.json").write_text(json.dumps(
        {"args": vars(args), "samples": samples, "figures": figures, "lost": lost,
         "torn": torn, "mismatched": mismatched,
         "failures": out["failures"], "faults": out["faults"]}, default=str))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
