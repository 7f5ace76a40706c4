"""`pivotd sim-cell --scene F`: run the simulated test cell standalone.

Serves the simulated robot controller over Modbus TCP (default 127.0.0.1:5021; port 0 picks a
free port) or over Modbus RTU on a serial device (``--robot-serial``, e.g. one end of a socat
pty pair), and with ``--frames-dir D`` renders both cameras' frames into ``D/x`` and ``D/y``
for the pylon camera emulator or folder cameras (drivers/sim/feeder.py). It prints one line
per thing it serves, flushed, then ``ready``::

    scene config/scenes/default.yaml seed 20261214 time_scale 1 tool 'stylus 1 mm'
    truth tool 1 true_tcp_mm 0.2300 -0.1700 -120.6200
    robot modbus-tcp 127.0.0.1:5021 unit 1
    frames x /tmp/frames/x
    frames y /tmp/frames/y
    ready

and on SIGTERM ``stopped after 12.500 s on the simulated clock (time_scale 1)``.

With ``--oracle-log F`` every MOVE the controller accepted is appended to ``F`` as one JSON
line once it ends (start joints, target, planned end, how far it got and why it ended) with
the safety oracle's verdict (drivers/sim/oracle.py: ``safe``, ``problems``,
``samples``); on stop it prints ``oracle N moves, U unsafe``.

The truth line is for people comparing a calibration with the scene; the daemon never sees it.
SIGTERM or SIGINT stop it cleanly (exit 0). A bad scene or argument exits 2 with one line.
"""

from __future__ import annotations

import argparse
import sys

HELP = "run the simulated test cell (robot controller on Modbus, camera frames) standalone"

DEFAULT_ROBOT_PORT = 5021  # the daemon's PLC server defaults to 5020


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default=None, metavar="FILE",
                        help="scene file (docs/scene.md) or shipped scene name (default, "
                        "fast, needle, ...; default: default)")
    parser.add_argument("--robot-host", default="127.0.0.1", metavar="HOST",
                        help="address the robot's Modbus TCP server binds (default 127.0.0.1)")
    parser.add_argument("--robot-port", type=int, default=None, metavar="PORT",
                        help=f"its TCP port (default {DEFAULT_ROBOT_PORT}; 0: a free port, "
                        "printed)")
    parser.add_argument("--robot-serial", default=None, metavar="DEV",
                        help="serve Modbus RTU on this serial device instead of TCP")
    parser.add_argument("--robot-baudrate", type=int, default=19200, metavar="BAUD",
                        help="RTU baud rate (default 19200)")
    parser.add_argument("--robot-parity", choices=("N", "E", "O"), default="N",
                        help="RTU parity (default N)")
    parser.add_argument("--robot-unit", type=int, default=1, metavar="ID",
                        help="Modbus unit (device) id (default 1)")
    parser.add_argument("--frames-dir", default=None, metavar="DIR",
                        help="render the cameras' frames into D/x and D/y (pylon emulator "
                        "ImageFilename folders)")
    parser.add_argument("--frame-interval", type=float, default=0.1, metavar="SECONDS",
                        help="pause between rendered frame pairs, real seconds (default 0.1)")
    parser.add_argument("--oracle-log", default=None, metavar="FILE",
                        help="append every executed move with the safety oracle's verdict to "
                        "F as JSON lines")


def _say(line: str) -> None:
    print(line, flush=True)


def _check(args: argparse.Namespace) -> None:
    from pivotd.errors import CliError

    if args.robot_serial is not None and args.robot_port is not None:
        raise CliError("--robot-serial and --robot-port exclude each other (RTU or TCP)")
    if args.robot_port is not None and not 0 <= args.robot_port <= 65535:
        raise CliError(f"--robot-port: {args.robot_port} is not a port number (0..65535)")
    if not 1 <= args.robot_unit <= 247:
        raise CliError(f"--robot-unit: {args.robot_unit} is not a Modbus unit id (1..247)")
    if not args.frame_interval >= 0:
        raise CliError(f"--frame-interval: {args.frame_interval} must be >= 0")


async def _serve(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    from pathlib import Path

    from pivotd.drivers.sim.world import SimCell
    from pivotd.errors import CliError
    from pivotd.resources import resolve_scene

    scene_path = resolve_scene(args.scene)
    cell = SimCell.from_file(scene_path)
    scene = cell.scene
    _say(f"scene {scene_path} seed {scene.seed} time_scale {scene.time_scale:g} "
         f"tool {scene.tool.name!r}")
    tcp = " ".join(f"{v:.4f}" for v in scene.tool.true_tcp_mm)
    _say(f"truth tool {scene.tool.tool_id} true_tcp_mm {tcp}")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    feeder_task: asyncio.Task[None] | None = None
    oracle_task: asyncio.Task[None] | None = None
    oracle_log: _OracleLog | None = None
    try:
        try:
            if args.robot_serial is not None:
                endpoint = await cell.start_robot_server(
                    "rtu", port=args.robot_serial, baudrate=args.robot_baudrate,
                    parity=args.robot_parity, device_id=args.robot_unit)
                _say(f"robot modbus-rtu {endpoint.serial_port} {args.robot_baudrate} "
                     f"{args.robot_parity}81 unit {endpoint.device_id}")
            else:
                port = DEFAULT_ROBOT_PORT if args.robot_port is None else args.robot_port
                endpoint = await cell.start_robot_server(
                    "tcp", host=args.robot_host, port=port, device_id=args.robot_unit)
                _say(f"robot modbus-tcp {endpoint.host}:{endpoint.port} "
                     f"unit {endpoint.device_id}")
        except OSError as exc:
            where = args.robot_serial or f"{args.robot_host}:{args.robot_port}"
            raise CliError(f"robot server on {where}: {exc.strerror or exc}") from exc
        if args.frames_dir is not None:
            from pivotd.drivers.sim.feeder import FrameFeeder

            root = Path(args.frames_dir)
            folders = {view: root / view for view in ("x", "y")}
            try:
                feeder = FrameFeeder(cell.feed_frames, folders)
            except OSError as exc:
                raise CliError(f"--frames-dir {root}: {exc.strerror or exc}") from exc
            feeder.feed_once()  # the first frames exist before "ready"
            for view, folder in folders.items():
                _say(f"frames {view} {folder}")
            feeder_task = asyncio.create_task(feeder.run(args.frame_interval, stop))
        if args.oracle_log is not None:
            try:
                oracle_log = _OracleLog(cell, Path(args.oracle_log))
            except OSError as exc:
                raise CliError(f"--oracle-log {args.oracle_log}: {exc.strerror or exc}") \
                    from exc
            oracle_task = asyncio.create_task(oracle_log.run(stop))
            _say(f"oracle log {args.oracle_log}")
        _say("ready")
        await stop.wait()
    finally:
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(signum)
        stop.set()
        if feeder_task is not None:
            try:
                await asyncio.wait_for(feeder_task, timeout=30.0)
            except (TimeoutError, asyncio.CancelledError):
                feeder_task.cancel()
        await cell.stop()
        if oracle_task is not None and oracle_log is not None:
            await oracle_task
            oracle_log.flush(final=True)
            _say(f"oracle {oracle_log.moves} moves, {oracle_log.unsafe} unsafe")
    clock = cell.clock
    _say(f"stopped after {clock.now():.3f} s on the simulated clock "
         f"(time_scale {clock.time_scale:g})")
    return 0


class _OracleLog:
    """Appends the controller's finished moves with the oracle's verdicts as JSON lines."""

    def __init__(self, cell: object, path: object) -> None:
        from pathlib import Path

        self.cell = cell
        self.oracle = cell.oracle()  # type: ignore[attr-defined]
        self.path = Path(path)  # type: ignore[arg-type]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.open("a", encoding="utf-8").close()
        self.written = 0
        self.moves = 0
        self.unsafe = 0

    def flush(self, final: bool = False) -> None:
        import json

        self.cell.controller.snapshot()  # type: ignore[attr-defined]  # up to now (lazy)
        log = self.cell.controller.move_log  # type: ignore[attr-defined]
        lines = []
        while self.written < len(log):
            record = log[self.written]
            if record.t_end is None and not final:
                break
            verdict = self.oracle.judge_record(record)
            self.moves += 1
            self.unsafe += 0 if verdict.safe else 1
            lines.append(json.dumps({**record.as_json(), "safe": verdict.safe,
                                     "problems": list(verdict.problems),
                                     "samples": verdict.samples}))
            self.written += 1
        if lines:
            with self.path.open("a", encoding="utf-8") as fh:
                fh.write("\n".join(lines) + "\n")

    async def run(self, stop: object) -> None:
        import asyncio

        while not stop.is_set():  # type: ignore[attr-defined]
            self.flush()
            try:
                await asyncio.wait_for(stop.wait(), 0.1)  # type: ignore[attr-defined]
            except TimeoutError:
                pass


def run(args: argparse.Namespace) -> int:
    import asyncio

    _check(args)
    code = asyncio.run(_serve(args))
    sys.stdout.flush()
    return code
