"""`pivotd check-config FILE [--set key.path=value ...]`: validate a daemon config.

Validates every section, checks what ``pivotd run`` checks before it starts (state_dir and
report_dir writable, the PLC and the robot not the same address: pivotd.preflight) and builds
(without connecting) the robot and camera drivers, so each driver checks its own keys.
Prints ``ok`` and a summary, or one line naming the key path and the reason (exit 2). What
the config allows but will not work as meant (pivotd.preflight.config_warnings: sim cameras
beside a Modbus robot) is a warning line on stderr, exit 0.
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
    if not args.no_drivers:
        from pivotd.devices import open_cameras, open_robot, open_sim_cell

        sim_cell = open_sim_cell(config)
        open_robot(config, sim_cell)
        open_cameras(config, sim_cell)
    print("ok")
    print(f"config: {config.source}")
    for line in config.summary():
        print(f"  {line}")
    for warning in config_warnings(config):
        print(f"pivotd check-config: warning: {warning}", file=sys.stderr)
    return 0
