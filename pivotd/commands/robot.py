"""`pivotd robot status|joints|move|reset-fault`: check the configured robot before the first
calibration.

    pivotd robot status --config F
    pivotd robot joints --config F
    pivotd robot move --config F --x 10 --tilt 20 [--speed 0.2] [--timeout 60]
                      [--tool N [--confirmed]]
    pivotd robot reset-fault --config F

Uses the robot driver and settings of the daemon config (``robot:``), connects, does one thing
and prints one line (or one error line on stderr, exit 2). ``move`` starts from the actual
joints: axes not given keep their current value; the move goes through the motion guard
(pivotd.procedure.motion, docs/safety.md) as a "manual" move: the joint limits (config and
controller), ``calibration.safety.max_move.manual``, the keep-in and keep-out zones along the
whole path with the nominal TCP and tip radius of *every* tool of the table (the tool in the
gripper is not known: a wrong ``--tool`` must not drive a longer tool into the cell) - or,
with ``--tool N --confirmed`` once ``pivotd camera grab`` has shown tool N mounted, of tool N
alone - the cell floor, the speed caps and the controller's readiness - before anything is
sent. ``reset-fault`` clears a
latched controller fault (and the simulated e-stop) once its cause is fixed.

``move`` and ``reset-fault`` take the robot locks (pivotd.daemon.robot_lock): the config's
state dir's and the host-wide one of the controller's endpoint; while a ``pivotd run`` holds
either (of this state dir or of any other one on this host talking to the same controller)
they refuse with error 209 and move nothing. Across hosts the controller's ownership lease
refuses a second master (error 211). A move to where the robot already is (within the
guard's 0.002 mm / deg) sends nothing and says so in one line. Numbers may be negative in any
form (``--x -1e1``, ``--x -inf``: refused by the guard, not taken for options). Lengths mm,
angles deg; ``--speed`` is a fraction of the controller's maximum speed (0 < speed <= 1),
capped further by the guard.
"""

from __future__ import annotations

import argparse
from typing import Any

HELP = ("check the robot: print its status or joints, move it to a joint position (through "
        "the motion guard) or reset a controller fault")

AXES = ("x", "y", "z", "azimuth", "tilt")
UNITS = {"x": "mm", "y": "mm", "z": "mm", "azimuth": "deg", "tilt": "deg"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="robot_command", metavar="ACTION", required=True)
    for name, text in (("status", "print the controller's status bits"),
                       ("joints", "print the actual joints (mm, deg)"),
                       ("move", "move to a joint position and wait until in position"),
                       ("reset-fault", "clear a latched controller fault (after its cause)")):
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("--config", metavar="FILE", default=None,
                       help="daemon config file (default: the embedded config/pivotd.yaml)")
        p.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY.PATH=VALUE",
                       help="override a config key (value parsed as YAML)")
        if name == "move":
            for axis in AXES:
                p.add_argument(f"--{axis}", type=float, default=None, metavar=UNITS[axis].upper(),
                               help=f"target {axis} in {UNITS[axis]} (default: keep the actual)")
            p.add_argument("--speed", type=float, default=0.2, metavar="FRACTION",
                           help="fraction of the maximum speed, 0 < speed <= 1 (default 0.2)")
            p.add_argument("--timeout", type=float, default=60.0, metavar="SECONDS",
                           help="in-position timeout in s (default 60)")
            p.add_argument("--tool", type=int, default=None, metavar="ID",
                           help="the tool the move is for (default: the lowest tool number); "
                           "every tool of the table is checked against the zones unless "
                           "--confirmed")
            p.add_argument("--confirmed", action="store_true",
                           help="the tool given by --tool is known to be mounted (seen with "
                           "`pivotd camera grab`): check its geometry alone")


def already_there(actual: Any, target: Any) -> bool:
    """True when ``target`` is within the motion guard's "already there" tolerance of
    ``actual`` on every axis (a NaN target never is)."""
    import numpy as np

    from pivotd.procedure.motion import ALREADY_THERE_DEG, ALREADY_THERE_MM

    delta = np.abs(target.as_array() - actual.as_array())
    return bool(np.all(delta[:3] <= ALREADY_THERE_MM) and np.all(delta[3:] <= ALREADY_THERE_DEG))


def _fmt(joints: Any) -> str:
    return ", ".join(f"{a}={getattr(joints, a):.4f} {UNITS[a]}" for a in AXES)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from pivotd.config import default_config_path, load_config
    from pivotd.errors import CliError

    if args.robot_command == "move":
        if all(getattr(args, a) is None for a in AXES):
            raise CliError("move: give at least one of --x --y --z --azimuth --tilt")
        if not 0.0 < args.speed <= 1.0:
            raise CliError(f"--speed {args.speed:g}: expected 0 < speed <= 1")
        if not 0.0 < args.timeout <= 3600.0:
            raise CliError(f"--timeout {args.timeout:g}: expected 0 < S <= 3600")
        if args.confirmed and args.tool is None:
            raise CliError("--confirmed: give --tool N, the tool seen mounted")
    config = load_config(args.config or default_config_path(), args.overrides)
    print(asyncio.run(_run(config, args)))
    return 0


async def _run(config: Any, args: argparse.Namespace) -> str:
    from pivotd.daemon.robot_lock import RobotLock, robot_endpoint
    from pivotd.devices import open_robot, open_sim_cell

    lock = None
    if args.robot_command in ("move", "reset-fault"):
        # refuse before connecting: a running daemon owns the link and the robot
        lock = RobotLock(config.state_dir, f"pivotd robot {args.robot_command}",
                         robot_endpoint(config.robot))
        lock.acquire()
    try:
        sim_cell = open_sim_cell(config) if config.robot.get("driver") == "sim" else None
        robot = open_robot(config, sim_cell)
        lease = getattr(robot, "lease", None)
        if lease is not None and args.robot_command in ("status", "joints"):
            lease.lease_s = 0.0  # only reading: never take the lease from a daemon
        try:
            await robot.connect()
            try:
                return await _act(robot, config, args)
            finally:
                await robot.close()
        finally:
            if sim_cell is not None:
                await sim_cell.stop()
    finally:
        if lock is not None:
            lock.release()


def guard_for(config: Any, robot: Any, tool_id: int | None = None,
              confirmed: bool = False) -> Any:
    """The motion guard of a commissioning move: the config's safety limits, the driver's
    joint limits, the cell's reference point and geometry, the tool table (every tool's
    geometry checked unless ``confirmed``: the operator has seen tool ``tool_id`` mounted)."""
    from pivotd.errors import CliError
    from pivotd.kinematics import DEFAULT_LIMITS
    from pivotd.procedure.motion import MotionGuard
    from pivotd.procedure.safety import SafetyGuard
    from pivotd.procedure.tool_table import table_of

    if tool_id is None:
        tool_id = min(config.tools)
    if tool_id not in config.tools:
        raise CliError(f"--tool {tool_id}: not in the config's tools "
                       f"({', '.join(str(t) for t in sorted(config.tools))})")
    limits = getattr(robot, "limits", None) or DEFAULT_LIMITS
    cal = config.calibration
    guard = SafetyGuard(cal.safety, limits, config.cell.reference_point_mm,
                        config.tools[tool_id].nominal_tcp_mm, config.cell.geometry,
                        tools=table_of(config.tools), tool_id=tool_id,
                        tip_radius_mm=config.tools[tool_id].tip_radius_mm)
    if confirmed:
        guard.confirm_tool()
    return MotionGuard(robot, guard, speed=1.0, move_timeout_s=cal.move_timeout_s)


async def _act(robot: Any, config: Any, args: argparse.Namespace) -> str:
    from pivotd.errors import KeepInViolation, KeepOutViolation, RobotConnectionLost, RobotError

    driver = config.robot.get("driver", "?")
    if args.robot_command == "status":
        s = await robot.status()
        if not s.connected:
            raise RobotConnectionLost(f"robot ({driver}): controller not answering")
        flags = [name for name, on in (("ready", s.ready), ("moving", s.moving),
                                       ("in-position", s.in_position), ("fault", s.fault),
                                       ("e-stop", s.estop)) if on]
        return (f"robot ({driver}): connected; {' '.join(flags) or 'no status bits set'}; "
                f"fault code {s.fault_code}")
    if args.robot_command == "joints":
        return f"robot ({driver}): {_fmt(await robot.read_joints())}"
    if args.robot_command == "reset-fault":
        reset = getattr(robot, "reset_fault", None)
        if reset is None:
            raise RobotError(f"robot ({driver}): the driver cannot reset faults")
        await reset()
        s = await robot.status()
        return (f"robot ({driver}): fault reset; "
                f"{'ready' if s.ready else 'not ready'}, fault code {s.fault_code}")
    guard = guard_for(config, robot, args.tool, args.confirmed)
    guard.speed = args.speed
    guard.move_timeout_s = args.timeout
    actual = await guard.read_joints()
    target = actual.replace(**{a: getattr(args, a) for a in AXES if getattr(args, a) is not None})
    if already_there(actual, target):
        # nothing to send (and nothing to check: the robot does not move)
        return f"robot ({driver}): already at {_fmt(actual)}; nothing to move"
    try:
        reached = await guard.move(target, "manual")
    except (KeepInViolation, KeepOutViolation) as exc:
        if "as if tool" not in str(exc):
            raise
        tool = guard.guard.tool_id
        raise type(exc)(f"{exc}; once `pivotd camera grab` shows tool {tool} mounted, give "
                        f"--tool {tool} --confirmed") from exc
    return f"robot ({driver}): moved to {_fmt(reached)} (speed {guard.last_speed:.3g})"
