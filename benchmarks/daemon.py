"""Benchmark: the daemon's memory (RSS) during a calibration and over many calibrations.

Two processes on 127.0.0.1, as on a cell: `pivotd sim-cell` (the robot controller on Modbus
TCP, both cameras' 2448 x 2048 frames rendered into folders) and `pivotd run` with the
``modbus-tcp`` robot driver and folder cameras on those frames, so the daemon's RSS is its own
(drivers, PLC server, vision, procedure, reports), not the simulator's. A PLC client
(pivotd.plc.client) runs pivot calibrations of tool 1 back to back: Reset, Start, DONE_SEQ.

Figures (VmRSS / VmHWM of the daemon from /proc, MB = 2**20 bytes):
- baseline: the idle daemon's RSS after READY, measured in the same run;
- peak: VmHWM (the kernel's high-water mark) after the first calibration, and the largest
  VmRSS sampled every 20 ms during any calibration (target <= 400 MB);
- growth: RSS after calibration 5 vs after the last (default 50), and the least-squares slope
  of RSS over calibrations 5..N (target: no growth).

The scene is the default cell at time_scale 20 with a settle time (2.5 real s; 0.6 s with
--small-frames) longer than two frame-feeder cycles, so that a grab after in-position does not
get a frame whose render began before it (the folder camera cannot tell; a stale frame makes a
pose fail with error 401). A failed calibration is counted and reported, and the run goes on.

The whole daemon: after the calibrations, the RSS and PSS (proportional set size: shared pages
split between the processes that map them, so the sum is what the processes really take) of
the daemon and each of its worker processes (vision x2, report, multiprocessing's resource
tracker), summed - the figure of docs/install.md (goal <= 600 MB). ``--cameras basler``: the
cameras are the Basler driver on the pylon camera emulator (PYLON_CAMEMU, fed with the same
frames), the configuration of a real cell.

Run: .venv/bin/python benchmarks/daemon.py [--calibrations 50] [--small-frames]
     [--cameras folder|basler]
Exit status 1 when the peak misses 400 MB or RSS grows by more than 5 % + 10 MB from 5 to N.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pivotd.plc import client as plc  # noqa: E402

TARGET_PEAK_MB = 400.0
TARGET_TREE_MB = 600.0  # the daemon and its workers together (PSS)
MB = 1024.0 * 1024.0


def proc_mb(pid: int, field: str) -> float:
    """VmRSS / VmHWM of ``pid`` in MB."""
    text = Path(f"/proc/{pid}/status").read_text()
    match = re.search(rf"^{field}:\s+(\d+) kB", text, re.M)
    if match is None:
        raise RuntimeError(f"/proc/{pid}/status has no {field}")
    return int(match.group(1)) * 1024 / MB


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def pss_mb(pid: int) -> float:
    match = re.search(r"^Pss:\s+(\d+) kB", Path(f"/proc/{pid}/smaps_rollup").read_text(), re.M)
    return int(match.group(1)) * 1024 / MB if match else 0.0


def process_name(pid: int) -> str:
    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    text = " ".join(c.decode(errors="replace") for c in cmd if c)
    if "resource_tracker" in text:
        return "resource tracker"
    if "spawn_main" in text or "multiprocessing" in text:
        return "worker"
    return "daemon" if " run " in f" {text} " else text[:40]


def tree_memory(pid: int) -> list[tuple[int, str, float, float]]:
    """(pid, name, RSS MB, PSS MB) of the daemon and each of its processes."""
    rows = []
    for p in [pid, *descendants(pid)]:
        try:
            rows.append((p, process_name(p), proc_mb(p, "VmRSS"), pss_mb(p)))
        except (OSError, RuntimeError):
            continue
    return rows


def start(args: list[str], folder: Path, name: str,
          extra_env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    env.pop("NOTIFY_SOCKET", None)
    with open(folder / f"{name}.out", "wb") as out, open(folder / f"{name}.err", "wb") as err:
        return subprocess.Popen([sys.executable, "-m", "pivotd", *args], cwd=REPO,
                                stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True)


def wait_for(path: Path, pattern: str, proc: subprocess.Popen[bytes], timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        match = re.search(pattern, path.read_text(errors="replace")) if path.exists() else None
        if match:
            return match.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise RuntimeError(f"{path.name}: no {pattern!r}:\n{path.read_text()[-2000:]}")


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
            return
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=15)


def write_scene(folder: Path, small: bool) -> Path:
    scene = yaml.safe_load((REPO / "config" / "scenes" / "default.yaml").read_text())
    scene["time_scale"] = 20.0
    # real s: 0.6 / 2.5; a full frame pair costs the feeder up to ~0.5 s here, and more
    # when the machine is busy (see the module docstring)
    scene["robot"]["settle_s"] = 12.0 if small else 50.0
    if small:
        for view in ("x", "y"):
            scene["cameras"][view].update(width_px=1024, height_px=1024)
    path = folder / "scene.yaml"
    path.write_text(yaml.safe_dump(scene, sort_keys=False))
    return path


def write_config(folder: Path, robot_port: int, cameras: str = "folder") -> Path:
    if cameras == "basler":
        views = {v: {"driver": "basler", "serial_number": serial,
                     "emulator_image_folder": str(folder / "frames" / v)}
                 for v, serial in (("x", "0815-0000"), ("y", "0815-0001"))}
    else:
        views = {v: {"driver": "folder", "folder": str(folder / "frames" / v),
                     "settle_s": 0.0, "wait_for_new": True, "only_after_grab": True,
                     "grab_timeout_s": 5.0}
                 for v in ("x", "y")}
    config = {
        "plc": {"host": "127.0.0.1", "port": 0},
        # on, as by default, on a free port (another daemon on this machine may hold 4840)
        "opcua": {"port": 0},
        "robot": {"driver": "modbus-tcp", "host": "127.0.0.1", "port": robot_port},
        "cameras": views,
        "tools": {1: {"name": "stylus 1 mm", "nominal_tcp_mm": [0.0, 0.0, -120.0]}},
        "state_dir": str(folder / "state"),
        "logging": {"level": "WARNING"},
    }
    path = folder / "pivotd.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


async def calibrate(port: int, pid: int) -> tuple[plc.PlcResult, float, float]:
    """One pivot calibration; (result, largest sampled VmRSS MB, wall s)."""
    peak = 0.0
    started = time.monotonic()

    def sample(_status: plc.Status) -> None:
        nonlocal peak
        peak = max(peak, proc_mb(pid, "VmRSS"))

    async with plc.PlcClient("127.0.0.1", port) as client:
        await client.reset()
        seq = await client.start(plc.JOB_PIVOT, 1)
        result = await client.wait_done(seq, timeout_s=300, on_progress=sample, check=False)
    return result, peak, time.monotonic() - started


def slope(xs: list[float], ys: list[float]) -> float:
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx if sxx else 0.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibrations", type=int, default=50)
    parser.add_argument("--small-frames", action="store_true",
                        help="1024 x 1024 frames instead of 2448 x 2048 (a quick run)")
    parser.add_argument("--cameras", choices=("folder", "basler"), default="folder",
                        help="basler: the Basler driver on the pylon camera emulator")
    args = parser.parse_args()
    if args.calibrations < 6:
        parser.error("--calibrations must be >= 6 (growth is measured from calibration 5)")
    folder = Path(tempfile.mkdtemp(prefix="pivotd-bench-daemon-"))
    scene = write_scene(folder, args.small_frames)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        sim = start(["sim-cell", "--scene", str(scene), "--robot-port", "0",
                     "--frames-dir", str(folder / "frames"), "--frame-interval", "0"],
                    folder, "sim-cell")
        procs.append(sim)
        robot_port = int(wait_for(folder / "sim-cell.out", r"robot modbus-tcp [\d.]+:(\d+)",
                                  sim, 60))
        wait_for(folder / "sim-cell.out", r"(?m)^(ready)$", sim, 60)
        config = write_config(folder, robot_port, args.cameras)
        daemon = start(["run", "--config", str(config), "--set", "logging.level=INFO"],
                       folder, "daemon",
                       {"PYLON_CAMEMU": "2"} if args.cameras == "basler" else None)
        procs.append(daemon)
        port = int(wait_for(folder / "daemon.err", r"ready: PLC server on [\d.]+:(\d+)",
                            daemon, 60))
        time.sleep(2.0)
        baseline = proc_mb(daemon.pid, "VmRSS")
        print(f"daemon pid {daemon.pid}, frames {'1024x1024' if args.small_frames else '2448x2048'}"
              f", work folder {folder}")
        print(f"baseline (idle daemon after READY): RSS {baseline:.1f} MB")
        after: list[float] = []
        peaks: list[float] = []
        failures: list[tuple[int, int]] = []
        hwm_first = 0.0
        for n in range(1, args.calibrations + 1):
            result, peak, wall = asyncio.run(calibrate(port, daemon.pid))
            if not result.ok:
                failures.append((n, result.code))
            rss = proc_mb(daemon.pid, "VmRSS")
            if n == 1:
                hwm_first = proc_mb(daemon.pid, "VmHWM")
            after.append(rss)
            peaks.append(peak)
            outcome = (f"TCP ({', '.join(f'{v:.4f}' for v in result.tcp_mm)}) mm" if result.ok
                       else f"FAILED with error {result.code}")
            print(f"calibration {n:2d}: {wall:5.1f} s, peak sampled {peak:6.1f} MB, after "
                  f"{rss:6.1f} MB, {outcome}", flush=True)
        hwm = proc_mb(daemon.pid, "VmHWM")
        tree = tree_memory(daemon.pid)
    finally:
        for proc in reversed(procs):
            stop(proc)
    n = args.calibrations
    growth = after[-1] - after[4]
    per_cal = slope(list(range(5, n + 1)), after[4:])
    peak_all = max(max(peaks), hwm)
    print()
    print(f"baseline idle RSS               {baseline:7.1f} MB")
    print(f"peak, first calibration (VmHWM) {hwm_first:7.1f} MB  ({hwm_first / baseline:.2f}x "
          f"baseline; target <= {TARGET_PEAK_MB:.0f} MB)")
    print(f"peak over all {n} (VmHWM)       {hwm:7.1f} MB")
    print(f"RSS after calibration 5         {after[4]:7.1f} MB")
    print(f"RSS after calibration {n:<2d}        {after[-1]:7.1f} MB  (growth {growth:+.1f} MB, "
          f"{100 * growth / after[4]:+.1f} %; slope {per_cal * 1000:+.0f} kB per calibration)")
    print(f"calibrations failed             {len(failures)} of {n}"
          + (f" ({', '.join(f'#{i}: {c}' for i, c in failures)})" if failures else ""))
    print(f"\nthe whole daemon after {n} calibrations ({args.cameras} cameras):")
    for pid, name, rss, pss in tree:
        print(f"  {pid:7d} {name:18s} RSS {rss:7.1f} MB  PSS {pss:7.1f} MB")
    total_rss = sum(r[2] for r in tree)
    total_pss = sum(r[3] for r in tree)
    print(f"  {len(tree)} processes          RSS {total_rss:7.1f} MB  PSS {total_pss:7.1f} MB"
          f"  (goal <= {TARGET_TREE_MB:.0f} MB)")
    ok = (peak_all <= TARGET_PEAK_MB and growth <= 0.05 * after[4] + 10.0
          and total_pss <= TARGET_TREE_MB)
    print("targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
