"""`pivotd check-config FILE [--set key.path=value ...]`: validate a daemon config.

Validates every section, checks what ``pivotd run`` checks before it starts (state_dir and
report_dir writable, the PLC and the robot not the same address: pivotd.preflight) and builds
(without connecting) the robot and camera drivers, so each driver checks its own keys.
Prints ``ok`` and a summary, or one line naming the key path and the reason (exit 2). The cell
(pivotd/procedure/cell_check.py): a keep-out box over a tool's flange or stem at its reference
pose (at load) or at the simulated robot's home, and a keep-in without the approach standoff,
are errors. What the config allows but will not work as meant is a warning line on stderr,
exit 0: a box of implausible size or place ("given in m or cm?"), sim cameras beside a Modbus
robot (pivotd.preflight.config_warnings).
"""

from __future__ import annotations

import argparse
import sys

HELP = "validate a daemon config file (and the drivers' settings) without touching devices"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", nargs="?", default=None,
                        help="config file (default: the embedded config/pivotd.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY.PATH=VALUE", help="override a key (value parsed as YAML)")
    parser.add_argument("--no-drivers", action="store_true",
                        help="skip building the drivers (only the config's own sections)")


def run(args: argparse.Namespace) -> int:
    from pivotd.config import default_config_path, load_config

    path = args.file or default_config_path()
    from pivotd.preflight import check_environment, config_warnings

    config = load_config(path, args.overrides)
    check_environment(config)
    from pivotd.procedure.bounds import configured_joint_limits
    from pivotd.procedure.cell_check import check_keep_out_clear_of_tools, implausible_keep_out

    warnings = implausible_keep_out(config, configured_joint_limits(config.robot))
    if not args.no_drivers:
        from pivotd.devices import open_cameras, open_robot, open_sim_cell

        sim_cell = open_sim_cell(config)
        open_robot(config, sim_cell)
        open_cameras(config, sim_cell)
        if sim_cell is not None:  # the simulated controller's power-on position
            check_keep_out_clear_of_tools(config, sim_cell.controller.settings.home,
                                          "home (the simulated robot's power-on position)")
    for line in warnings:
        print(f"warning: {line}", file=sys.stderr)
    print("ok")
    print(f"config: {config.source}")
    for line in config.summary():
        print(f"  {line}")
    for warning in config_warnings(config):
        print(f"pivotd check-config: warning: {warning}", file=sys.stderr)
    return 0
