"""`pivotd job start|reset|stop|clear|abort`: command a running daemon over its PLC port, as
the PLC does (pivotd/plc/client.py: the CMD_CODE/CMD_SEQ handshake of
docs/plc-register-map.md), for commissioning without a PLC or mbpoll.

    pivotd job start --job 1 --tool 1 [--no-wait] [--json]   # or --job pivot-calibration
    pivotd job reset | stop | clear | abort
    pivotd job start --job verify --tool 2 --tls --cert operator.pem --key operator.key

``start`` brings the daemon to Idle first only when it is Stopped or Complete (Reset, as a
PLC's sequence does; an Aborted daemon needs ``clear`` first: a fault is acknowledged by a
person), sends Start and, unless ``--no-wait``, follows STATE / PROGRESS / POSE_INDEX until
DONE_SEQ says the job ended, then prints the result block (TCP mm, u95 um, RMS um) or the
error code with its meaning. ``reset`` (Stopped/Complete -> Idle), ``stop`` (-> Stopped),
``clear`` (Aborted -> Stopped), ``abort`` (-> Aborted, the robot stops) wait for the state
they lead to. On the Modbus/TCP Security port the certificate needs the ``operator`` role
(writes). Exit 0 when done (``start``: the job's result code 0), 1 when the daemon refused
the command, the job failed or the daemon cannot be reached, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from typing import Any

HELP = "start a job on the running daemon, or reset/stop/clear/abort it (over the PLC port)"

ACTIONS = ("start", "reset", "stop", "clear", "abort")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pivotd.commands import plcport

    parser.add_argument("action", choices=ACTIONS, metavar="ACTION",
                        help="start (a job), reset (to Idle), stop, clear (a fault: Aborted "
                             "-> Stopped) or abort")
    parser.add_argument("--job", default=None, metavar="JOB",
                        help="start: job number or name (1 pivot-calibration, 2 verify, "
                             "3 camera-to-robot-calibration, 4 repeatability)")
    parser.add_argument("--tool", type=int, default=None, metavar="ID",
                        help="start: tool id of the config's tool table")
    parser.add_argument("--no-wait", action="store_true",
                        help="start: return once the daemon acknowledged the Start")
    parser.add_argument("--job-timeout", type=float, default=600.0, metavar="SECONDS",
                        help="start: give up waiting for the result after this many seconds "
                             "(default 600)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    plcport.add_arguments(parser, role="operator")


def job_number(text: str) -> int:
    """A JOB register value from a number or a job name (the job classes' table)."""
    from pivotd.errors import CliError
    from pivotd.procedure.jobs import JOB_CLASSES

    names = {cls.name: number for number, cls in JOB_CLASSES.items()}
    if text.strip().isdigit() and int(text) in JOB_CLASSES:
        return int(text)
    if text in names:
        return names[text]
    known = ", ".join(f"{number} {cls.name}" for number, cls in sorted(JOB_CLASSES.items()))
    raise CliError(f"--job {text}: not a job (known: {known})")


def _check(args: argparse.Namespace) -> tuple[int, int] | None:
    from pivotd.errors import CliError

    if args.action != "start":
        for option, value in (("--job", args.job), ("--tool", args.tool)):
            if value is not None:
                raise CliError(f"{option}: only with start (not with {args.action})")
        return None
    if args.job is None or args.tool is None:
        raise CliError("start: give --job N (or its name) and --tool ID")
    if not args.job_timeout > 0:
        raise CliError(f"--job-timeout {args.job_timeout}: must be > 0 s")
    return job_number(args.job), args.tool


def _um(value: float | None) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value * 1000:.2f} um"


async def _act(args: argparse.Namespace, point: Any, start: tuple[int, int] | None,
               config: Any) -> dict[str, Any]:
    from pivotd.commands.demo import _ProgressPrinter
    from pivotd.commands.status import error_meaning
    from pivotd.plc import client as plc_client

    plc = plc_client.PlcClient(point.host, point.port, tls=point.tls, timeout_s=args.timeout)
    await plc.connect()
    try:
        await plc.check_map()
        if start is None:
            status = await getattr(plc, args.action)()
            return {"action": args.action, "ok": True, "state": status.state,
                    "state_name": status.state_name, "error_code": status.error_code}
        job, tool = start
        status = await plc.read_status()
        if status.state in (plc_client.STOPPED, plc_client.COMPLETE):
            await plc.reset()
        seq = await plc.start(job, tool)
        if not args.json:
            print(f"Start job {job} tool {tool} (CMD_SEQ {seq}) acknowledged", flush=True)
        if args.no_wait:
            status = await plc.read_status()
            return {"action": "start", "ok": True, "seq": seq, "job_id": job, "tool_id": tool,
                    "state": status.state, "state_name": status.state_name}
        import time

        poses = config.calibration.poses if job == 1 else None
        printer = None if args.json else _ProgressPrinter(time.monotonic(), poses)
        result = await plc.wait_done(seq, timeout_s=args.job_timeout, check=False,
                                     on_progress=printer)
        status = await plc.read_status()
        out = {"action": "start", "ok": result.ok, "seq": seq, "job_id": job,
               "tool_id": tool, "state": status.state, "state_name": status.state_name,
               "result": result.as_dict(),
               "error": error_meaning(result.code) if result.code else None}
        return out
    finally:
        plc.close()


def run(args: argparse.Namespace) -> int:
    from pivotd.commands import plcport
    from pivotd.config import default_config_path, load_config
    from pivotd.plc.client import CommandRejected, PlcClientError

    start = _check(args)
    config = load_config(args.config or default_config_path(), args.overrides)
    point = plcport.endpoint(args, config, role="operator")
    try:
        out = asyncio.run(_act(args, point, start, config))
    except CommandRejected as exc:
        from pivotd.commands.status import error_meaning

        print(f"pivotd job {args.action}: the daemon refused it in state "
              f"{exc.status.state_name} (error {exc.error_code}: "
              f"{error_meaning(exc.error_code)})"
              + (" - an Aborted daemon needs `pivotd job clear` first"
                 if exc.status.state_name == "Aborted" else ""), file=sys.stderr)
        return 1
    except PlcClientError as exc:
        print(f"pivotd job {args.action}: daemon at {point.address}: {exc}"
              f"{plcport.unreachable_hint(point)}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    elif "result" in out:
        r = out["result"]
        if out["ok"]:
            tcp = r["tcp_mm"]
            what = ("TCP (" + ", ".join(f"{v:.4f}" for v in tcp) + ") mm, "
                    if tcp and None not in tcp else "")
            print(f"job {out['job_id']} tool {out['tool_id']} (seq {out['seq']}) ok: {what}"
                  f"u95 {_um(r['tcp_u95_mm'])}, RMS {_um(r['rms_mm'])}, {r['poses_used']} poses;"
                  f" state {out['state_name']}")
        else:
            print(f"job {out['job_id']} tool {out['tool_id']} (seq {out['seq']}) FAILED with "
                  f"error {r['code']}: {out['error']}; state {out['state_name']} "
                  "(`pivotd status` shows more; `pivotd job clear` acknowledges it)")
    else:
        print(f"{args.action}: state {out['state_name']}")
    return 0 if out["ok"] else 1
