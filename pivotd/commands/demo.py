"""`pivotd demo [--scene FILE|NAME] [--out DIR] [--json] [--keep]`: a whole pivot calibration
on the simulated cell.

Three parts in this one process, talking over loopback Modbus TCP as on a real cell:

* the simulated cell (drivers/sim/world.py): its robot controller served on a free port of
  127.0.0.1 by the cell's own Modbus server, its two cameras rendering the tool at the robot's
  true pose;
* the daemon (pivotd/daemon/service.py, the same code as ``pivotd run``) with the embedded
  config, the ``modbus-tcp`` robot driver pointed at that server, the ``sim`` cameras sharing
  the cell, its PLC server on a free port of 127.0.0.1, state and reports in the output folder;
* a PLC (pivotd/plc/client.py) that resets the daemon, starts the pivot calibration of tool 1,
  follows STATE / PROGRESS / POSE_INDEX and reads the result block when DONE_SEQ says so.

It prints the status page's URL once the daemon is up (the config's ``http.port``, a free port
when that one is taken, or ``--http-port``). At the end it prints the TCP read from the PLC
registers beside the scene's true TCP (which the daemon never sees) and the error in um, where
the report folder is (its index.html shows everything), the ``pivotd results --state-dir``
command for the run's history and the output folder (``--out DIR``, default a new
``~/.local/state/pivotd/demo/<time>`` folder, or under ``$XDG_STATE_HOME``; kept). A failed
calibration prints its reason and report too (and with ``--json`` one object with ``"ok":
false``), and the demo's PLC recovers the daemon as a PLC should: Clear from Aborted, then
Reset. ``--keep``: the daemon and its page stay up after the result until Ctrl-C. Exit 0 when the
calibration succeeded within ``--max-error-um`` of the truth, 1 otherwise, 2 for bad input.
``--json``: one object on the last line, ``{"tcp_mm", "tcp_u95_mm", "tcp_sigma_mm",
"true_tcp_mm", "error_um", "poses", "image_pairs", "robot_moves", "sim_time_s", "rms_mm",
"bound_assumes", ...}`` (lengths mm, errors um, sim_time_s simulated seconds of the
calibration; bound_assumes: the budget's line of what the bound takes as exact).

The simulated clock runs ``--time-scale`` times faster than real time (default 20): moves and
settling take less wall time, every reported duration is still simulated seconds. The clock
stands still while the cell renders a frame, but not while the daemon computes, so at x20 the
daemon's own computing time counts 20 times in ``sim_time_s``; ``--time-scale 1`` gives the
cycle time a real cell with these motion times would have (and takes that long).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = "calibrate a tool on the simulated cell: daemon + simulated robot/cameras + a PLC client"

#: Accept the demo's calibration only within this distance of the true TCP (um).
DEFAULT_MAX_ERROR_UM = 20.0
DEFAULT_TIME_SCALE = 20.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="FILE", default=None,
                        help="scene file or shipped scene name (default, fast, needle, ...; "
                             "default: default)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="daemon config the demo's daemon runs (default: the shipped "
                             "config/pivotd.yaml); its robot, PLC, scene and folders are "
                             "pointed at the demo's own")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object with the figures on the last line")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="state and report folder (default: a new folder "
                             "$XDG_STATE_HOME/pivotd/demo/<time>, i.e. "
                             "~/.local/state/pivotd/demo/<time>; named at the end)")
    parser.add_argument("--tool", type=int, default=1, metavar="ID",
                        help="tool id of the config's tool table (default 1)")
    parser.add_argument("--time-scale", type=float, default=DEFAULT_TIME_SCALE, metavar="FACTOR",
                        help=f"simulated seconds per real second (default "
                             f"{DEFAULT_TIME_SCALE:g}; 0: the scene's own time_scale)")
    parser.add_argument("--max-error-um", type=float, default=DEFAULT_MAX_ERROR_UM,
                        metavar="UM", help="fail (exit 1) if the TCP is further than this "
                        f"from the truth (default {DEFAULT_MAX_ERROR_UM:g} um)")
    parser.add_argument("--timeout", type=float, default=120.0, metavar="SECONDS",
                        help="give up after this many seconds of calibration (default 120)")
    parser.add_argument("--http-port", type=int, default=None, metavar="PORT",
                        help="status page port (default: the config's http.port, 8020, or a "
                             "free port when that is in use; 0: a free port)")
    parser.add_argument("--keep", action="store_true",
                        help="after the result, keep the daemon and its status page running "
                             "until Ctrl-C")
    parser.add_argument("--verbose", action="store_true", help="show the daemon's log (INFO)")


def _scene_path(arg: str | None) -> Path:
    from pivotd.resources import resolve_scene

    return resolve_scene(arg)


def default_demo_root() -> Path:
    """Where demo runs keep their output: ``$XDG_STATE_HOME/pivotd/demo``, else
    ``~/.local/state/pivotd/demo`` (the XDG base directory spec's state home). Never the
    system temp dir: the reports are what a person wants to look at afterwards."""
    import os

    xdg = os.environ.get("XDG_STATE_HOME")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "state"
    return base / "pivotd" / "demo"


def _out_dir(arg: str | None) -> Path:
    """``--out DIR`` (created), or a new ``<demo root>/<YYYYmmdd-HHMMSS>[-n]`` folder."""
    import time

    from pivotd.errors import CliError

    if arg is None:
        root = default_demo_root()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for n in range(1, 1000):
            path = root / (stamp if n == 1 else f"{stamp}-{n}")
            try:
                path.mkdir(parents=True, exist_ok=False)
                return path
            except FileExistsError:
                continue
            except OSError as exc:
                raise CliError(f"cannot create the demo folder {path} ({exc.strerror}): give "
                               "--out DIR") from exc
        raise CliError(f"{root}: too many demo folders for {stamp}; give --out DIR")
    path = Path(arg).resolve()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {path}: cannot create ({exc.strerror})") from exc
    return path


def _can_bind(host: str, port: int) -> bool:
    """Whether ``host:port`` is free to listen on now (port 0 always is)."""
    import socket

    if port == 0:
        return True
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def _devices_on(cell: Any) -> Any:
    """``open_devices`` for the daemon with its simulated devices on the demo's own cell.

    The demo's cell also serves the robot over Modbus, so the ``sim`` cameras must render
    that cell, not a second one the daemon would build from ``sim.scene``.
    """
    from pivotd.devices import Devices, HealthTrackedCamera, open_cameras, open_robot

    def open_devices(config: Any) -> Devices:
        robot = open_robot(config, cell)
        cameras = open_cameras(config, cell)
        flags = {name: False for name in cameras}
        tracked = {name: HealthTrackedCamera(cam, flags) for name, cam in cameras.items()}
        return Devices(robot=robot, cameras=tracked, sim_cell=cell, camera_ok=flags)

    return open_devices


def _ready_notifier() -> Any:
    """A Notifier that talks to no service manager and sets ``ready_event`` on READY=1."""
    import asyncio

    from pivotd.daemon.sdnotify import Notifier

    class ReadyNotifier(Notifier):
        def __init__(self) -> None:
            super().__init__(address="")
            self.ready_event = asyncio.Event()

        def notify(self, *fields: str) -> bool:
            if "READY=1" in fields:
                self.ready_event.set()
            return False

    return ReadyNotifier()


class _ProgressPrinter:
    """Prints a line whenever STATE, POSE_INDEX or PROGRESS changes.

    Poses are numbered from 1 as POSE_INDEX, the journal and the report files (pose01...)
    number them; POSE_INDEX 0 (before the first pose) is shown as "-"."""

    def __init__(self, started: float, poses: int | None = None) -> None:
        self.started = started
        self.poses = poses
        self.last: tuple[int, int, int] | None = None

    def __call__(self, status: Any) -> None:
        import time

        key = (status.state, status.pose_index, status.progress)
        if key == self.last:
            return
        self.last = key
        pose = "-" if status.pose_index == 0 else str(status.pose_index)
        if self.poses and status.pose_index:
            pose += f"/{self.poses}"
        print(f"  {time.monotonic() - self.started:5.1f} s  {status.state_name:<10} "
              f"pose {pose:<5}  {status.progress:3d} %", flush=True)


async def _to_idle(plc: Any) -> Any:
    """Bring the daemon to Idle as docs/plc-register-map.md says: Aborted needs Clear (then
    it is Stopped), Stopped and Complete need Reset."""
    from pivotd.plc import client as plc_client

    status = await plc.read_status()
    if status.state == plc_client.ABORTED:
        print(f"PLC: Clear (state Aborted, error {status.error_code})", flush=True)
        await plc.clear()
    return await plc.reset()


async def _demo(args: argparse.Namespace) -> int:
    import asyncio
    import dataclasses
    import json
    import math
    import shutil
    import time

    import numpy as np

    from pivotd.config import default_config_path, load_config
    from pivotd.daemon import service as service_module
    from pivotd.daemon.logs import setup_logging
    from pivotd.drivers.sim.scene import load_scene
    from pivotd.drivers.sim.world import SimCell
    from pivotd.errors import CliError
    from pivotd.plc import client as plc_client
    from pivotd.plc.client import PlcClient, PlcClientError
    from pivotd.procedure.jobs import PivotCalibrationJob

    scene_path = _scene_path(args.scene)
    if not args.time_scale >= 0:
        raise CliError(f"--time-scale {args.time_scale}: must be >= 0")
    scene = load_scene(scene_path)
    if args.time_scale > 0:
        scene = dataclasses.replace(scene, time_scale=args.time_scale)
    # the cell builds its own clock, which stands still while frames render
    cell = SimCell(scene, source=scene_path)
    out = _out_dir(args.out)
    true_tcp = np.asarray(cell.true_tcp_mm, dtype=float)
    true_radius_um = 1000.0 * float(scene.tool.tip_radius_mm)

    endpoint = await cell.start_robot_tcp("127.0.0.1", 0)
    overrides = [
        f"robot={{driver: modbus-tcp, host: 127.0.0.1, port: {endpoint.port}}}",
        "plc.host=127.0.0.1", "plc.port=0",
        f"sim.scene={json.dumps(str(scene_path))}",
        f"state_dir={json.dumps(str(out / 'state'))}",
        f"report_dir={json.dumps(str(out / 'reports'))}",
        f"logging.level={'INFO' if args.verbose else 'WARNING'}",
    ]
    if args.http_port is not None:
        if not 0 <= args.http_port <= 65535:
            await cell.stop()
            raise CliError(f"--http-port {args.http_port}: not a port number (0..65535)")
        overrides.append(f"http.port={args.http_port}")
    try:
        config_path = Path(args.config) if args.config else default_config_path()
        if not config_path.is_file():
            raise CliError(f"--config {config_path}: no such file")
        config = load_config(config_path, overrides)
        if config.http is not None and not _can_bind(config.http.host, config.http.port):
            # another daemon (or demo) has the page's port: this demo's page on a free one
            print(f"  (status page port {config.http.host}:{config.http.port} in use: a free "
                  "port instead)", flush=True)
            config = load_config(config_path, [*overrides, "http.port=0"])
    except Exception:
        await cell.stop()
        raise
    if args.tool not in config.tools:
        await cell.stop()
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)  # our own, still empty
        raise CliError(f"--tool {args.tool}: not in the config's tool table "
                       f"({', '.join(str(t) for t in sorted(config.tools))})")
    if config.sim.render_processes:  # the cameras' renderer off the loop's process
        cell.start_render_workers()
    setup_logging(config.logging.level)
    print(f"pivotd demo: scene {scene_path.name} (tool {scene.tool.name!r}, seed {scene.seed}, "
          f"time x{cell.clock.time_scale:g})", flush=True)
    print(f"  robot controller  Modbus TCP 127.0.0.1:{endpoint.port}", flush=True)

    notifier = _ready_notifier()
    service = service_module.Service(config, notifier=notifier,
                                     device_opener=_devices_on(cell))
    result: plc_client.PlcResult | None = None
    failure = ""
    sim_time = 0.0
    run_task = asyncio.create_task(service.run())
    ready = asyncio.create_task(notifier.ready_event.wait())
    await asyncio.wait({run_task, ready}, return_when=asyncio.FIRST_COMPLETED)
    if run_task.done():
        ready.cancel()
        await cell.stop()
        print("pivotd demo: the daemon did not start (see its log above)", file=sys.stderr)
        return 1
    assert service.plc is not None
    print(f"  daemon PLC server Modbus TCP 127.0.0.1:{service.plc.port}", flush=True)
    print(f"  state and reports {out}", flush=True)
    url = service.observability.url if service.observability is not None else None
    print(f"  status page       {url or 'off (config http: null)'}", flush=True)
    started = time.monotonic()
    try:
        async with PlcClient("127.0.0.1", service.plc.port) as plc:
            status = await plc.check_map()
            print(f"PLC: map version {status.map_version}, TEST_FLOAT {status.test_float:g}, "
                  f"state {status.state_name}", flush=True)
            await _to_idle(plc)
            sim_started = cell.clock.now()
            seq = await plc.start(PivotCalibrationJob.number, args.tool)
            print(f"PLC: Start pivot calibration of tool {args.tool} (CMD_SEQ {seq})",
                  flush=True)
            result = await plc.wait_done(
                seq, timeout_s=args.timeout, check=False,
                on_progress=_ProgressPrinter(started, config.calibration.poses))
            sim_time = cell.clock.now() - sim_started
            if not result.ok:
                record = _record(service, seq)
                failure = (f"the calibration failed with error {result.code}: "
                           f"{record.get('message') or 'see the report'}")
            await _to_idle(plc)  # a failed job left it Aborted: Clear, then Reset
    except PlcClientError as exc:
        failure = str(exc)
    if run_task.done():  # the daemon ended by itself (or by a signal) during the job
        code = await run_task
        if code != 0 and not failure:
            failure = f"the daemon exited with {code}"
    wall = time.monotonic() - started
    report = service.reports_written[-1] if service.reports_written else None
    state_dir = out / "state"
    if result is None or not result.ok:
        record = _record(service, result.seq) if result is not None else {}
        if report is not None:
            print(f"report   {report}")
            print(f"         {report / 'index.html'} (open in a browser)")
        print(f"history  pivotd results --state-dir {state_dir}")
        print(f"output   {out}")
        if args.json:
            print(json.dumps({
                "ok": False, "error_code": result.code if result is not None else None,
                "error": failure, "message": record.get("message"),
                "poses": result.poses_used if result is not None else None,
                "image_pairs": record.get("image_pairs"),
                "robot_moves": record.get("robot_moves"),
                "tcp_u95_mm": _rounded(record.get("tcp_u95_mm")),
                "true_tcp_mm": [float(v) for v in true_tcp],
                "time_scale": cell.clock.time_scale, "wall_time_s": round(wall, 2),
                "report": str(report) if report else None, "status_page": url,
                "state_dir": str(state_dir), "out": str(out)}))
        sys.stdout.flush()
        print(f"pivotd demo: {failure}", file=sys.stderr)
        await _finish(service, run_task, cell, keep=args.keep, url=url)
        return 1

    record = _record(service, result.seq)
    tcp = np.asarray(result.tcp_mm, dtype=float)
    error_um = float(np.linalg.norm(tcp - true_tcp) * 1000.0)
    summary = {
        "ok": True,
        "tcp_mm": [round(float(v), 6) for v in tcp],
        "true_tcp_mm": [float(v) for v in true_tcp],
        "error_um": round(error_um, 3),
        "poses": result.poses_used,
        "image_pairs": int(record.get("image_pairs") or 0),
        "robot_moves": int(record.get("robot_moves") or 0),
        "sim_time_s": round(sim_time, 3),
        "rms_mm": round(float(result.rms_mm), 6) if math.isfinite(result.rms_mm) else None,
        # the reported uncertainty: 95 % bound on the 3-D TCP error, 1 sigma per flange axis;
        # None when the record has none
        "tcp_u95_mm": _rounded(record.get("tcp_u95_mm")),
        "tcp_sigma_mm": ([_rounded(v) for v in record["tcp_sigma_mm"]]
                         if isinstance(record.get("tcp_sigma_mm"), list) else None),
        "error_within_u95": (bool(error_um / 1000.0 <= record["tcp_u95_mm"])
                             if isinstance(record.get("tcp_u95_mm"), (int, float)) else None),
        "max_mm": round(float(result.max_mm), 6) if math.isfinite(result.max_mm) else None,
        # what the bound takes as exact (docs/uncertainty.md); "" when every input is given
        "bound_assumes": ((record.get("details") or {}).get("uncertainty") or {}).get(
            "assumptions"),
        "time_scale": cell.clock.time_scale,
        "wall_time_s": round(wall, 2),
        "report": str(report) if report else None,
        "status_page": url,
        # the tool's health from the same images (docs/tool-health.md); None without figures
        "health": record.get("health") if isinstance(record.get("health"), dict) else None,
        "state_dir": str(state_dir),
        "out": str(out),
    }
    fmt = ", ".join
    print(f"TCP      ({fmt(f'{v:9.4f}' for v in tcp)}) mm  (PLC registers 36-41)")
    print(f"true TCP ({fmt(f'{v:9.4f}' for v in true_tcp)}) mm  (scene {scene_path.name})")
    u95 = summary["tcp_u95_mm"]
    sigma = summary["tcp_sigma_mm"]
    print("u95      " + (f"{u95 * 1000:.2f} um (tcp_u95_mm {u95:.6f}: 95 % bound on the TCP "
                         f"error; 1 sigma x/y/z {', '.join(f'{v * 1000:.2f}' for v in sigma)} um)"
                         if u95 is not None and sigma else "n/a"))
    if summary["bound_assumes"]:
        print(f"         {summary['bound_assumes']} (docs/uncertainty.md)")
    print(f"error    {error_um:.2f} um; RMS {result.rms_mm * 1000:.2f} um, max "
          f"{result.max_mm * 1000:.2f} um over {result.poses_used} poses")
    print(f"cost     {summary['image_pairs']} image pairs, {summary['robot_moves']} robot moves, "
          f"{sim_time:.1f} s on the simulated clock at x{cell.clock.time_scale:g}, "
          f"{wall:.1f} s wall")
    health = summary["health"]
    if health is not None:
        print(f"tool     tip radius {health['tip_radius_um']:.2f} +- "
              f"{health['tip_radius_u95_um']:.2f} um (scene {true_radius_um:.0f} um), "
              f"out-of-roundness {health['out_of_roundness_um']:.2f} um, ball offset "
              f"{health['ball_offset_um']:.2f} um, stem angle {health['stem_angle_deg']:.4f} "
              f"deg (docs/tool-health.md)")
    print(f"report   {report}")
    if report is not None:
        print(f"         {report / 'index.html'} (open in a browser)")
    print(f"history  pivotd results --state-dir {state_dir}")
    print(f"output   {out} (state/ and reports/ of this run; kept)")
    ok = error_um <= args.max_error_um
    if not ok:
        print(f"pivotd demo: error {error_um:.2f} um is above --max-error-um "
              f"{args.max_error_um:g}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    sys.stdout.flush()
    code = await _finish(service, run_task, cell, keep=args.keep, url=url)
    return 0 if ok and code == 0 else 1


async def _finish(service: Any, run_task: Any, cell: Any, *, keep: bool,
                  url: str | None) -> int:
    """Stop the daemon and the cell; with ``keep``, only after Ctrl-C or SIGTERM (the daemon's
    own signal handlers end its run), so the status page stays open to be looked at."""
    if keep and not run_task.done():
        where = f" at {url}" if url else ""
        print(f"pivotd demo: the daemon and its status page{where} keep running; Ctrl-C "
              "ends the demo", flush=True)
    else:
        service.request_stop()
    try:
        return int(await run_task)
    finally:
        await cell.stop()


def _rounded(value: Any, digits: int = 6) -> float | None:
    """A finite number rounded, else None."""
    import math

    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return round(float(value), digits)
    return None


def _record(service: Any, seq: int) -> dict[str, Any]:
    """The history record of the Start ``seq`` (image pairs and robot moves are not on the
    registers)."""
    store = getattr(service, "store", None)
    if store is None:
        return {}
    for record in store.newest_first():
        if record.get("seq") == seq and record.get("job_id") == 1:
            return record
    return {}


def run(args: argparse.Namespace) -> int:
    import asyncio

    return asyncio.run(_demo(args))
