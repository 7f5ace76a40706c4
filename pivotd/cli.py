"""The `pivotd` command line: one sub-command per module in pivotd/commands.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Modules import their heavy dependencies inside ``run`` so that
``pivotd --help`` stays fast. A :class:`pivotd.errors.PivotdError` (or ``CliError``) escaping
``run`` is printed as one line on stderr with exit code 2, never as a traceback. A reader that
closes the pipe (``pivotd check-config | head -1``) ends the command quietly (exit 141, as
SIGPIPE would), for every command.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from pivotd.errors import PivotdError

# command name -> module; the order is the order of `pivotd --help`.
COMMANDS: dict[str, str] = {
    "locate": "pivotd.commands.locate",
    "difference": "pivotd.commands.difference",
    "solve-tcp": "pivotd.commands.solve_tcp",
    "sim-cell": "pivotd.commands.sim_cell",
    "robot": "pivotd.commands.robot",
    "camera": "pivotd.commands.camera",
    "check-config": "pivotd.commands.check_config",
    "run": "pivotd.commands.run",
    "demo": "pivotd.commands.demo",
    "status": "pivotd.commands.status",
    "job": "pivotd.commands.job",
    "plc": "pivotd.commands.plc",
    "opcua": "pivotd.commands.opcua",
    "results": "pivotd.commands.results",
}


class OneLineParser(argparse.ArgumentParser):
    """Usage errors are one line on stderr and exit code 2, like every other bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")

    def unrecognized(self, extra: Sequence[str]) -> NoReturn:
        """Arguments no option of this (sub)command takes: blamed on it, not on ``pivotd``,
        with the option meant when one is close (``--sett`` -> ``--set``)."""
        options = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        first = next((e.split("=", 1)[0] for e in extra if e.startswith("-")), "")
        close = difflib.get_close_matches(first, options, n=1, cutoff=0.6) if first else []
        hint = f"; did you mean {close[0]}?" if close else ""
        self.error(f"unrecognized arguments: {' '.join(extra)}{hint}")

    def parse_known_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                         namespace: argparse.Namespace | None = None
                         ) -> tuple[argparse.Namespace, list[str]]:
        return super().parse_known_args(
            None if args is None else numbers_joined(self, list(args)), namespace)


def numbers_joined(parser: argparse.ArgumentParser, args: list[str]) -> list[str]:
    """``args`` with every value of a numeric option of ``parser`` that starts with ``-``
    joined to its option (``--x -1e308`` -> ``--x=-1e308``): argparse takes ``-1e308``,
    ``-inf`` or ``-1e-3`` for options otherwise, and the command would never see (and refuse
    with its own message) the number."""
    out: list[str] = []
    i = 0
    while i < len(args):
        token = args[i]
        action = parser._option_string_actions.get(token)  # noqa: SLF001 - argparse's table
        if (action is not None and action.nargs is None and action.type in (float, int)
                and i + 1 < len(args) and args[i + 1].startswith("-")
                and _is_number(args[i + 1])):
            out.append(f"{token}={args[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _version() -> str:
    """The installed distribution's version (the source tree's pyproject when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pivotd")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; with ``only``, import just that command's module."""
    parser = OneLineParser(
        prog="pivotd", description="Pivot-point (TCP) calibration daemon for rod tools."
    )
    parser.add_argument("--version", action="version", version=f"pivotd {_version()}")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", parser_class=OneLineParser
    )
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # a command not built yet is simply not offered
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        _add_verbose(p)
        p.set_defaults(_run=module.run, _parser=p)
    return parser


def _add_verbose(parser: argparse.ArgumentParser) -> None:
    """``--verbose`` on every command (and sub-command): the INFO log lines on stderr (``run``
    and ``demo``: the daemon's log at INFO, whatever logging.level says)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for action in subs:
        for child in action.choices.values():
            _add_verbose(child)
            child.set_defaults(_parser=child)  # usage errors name the sub-command
    if not any("--verbose" in a.option_strings for a in parser._actions):
        parser.add_argument("--verbose", action="store_true",
                            help="show the log lines (INFO) on stderr")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in COMMANDS else None)
    args, extra = parser.parse_known_args(argv)
    run = getattr(args, "_run", None)
    if extra:
        command_parser = getattr(args, "_parser", None)
        (command_parser if isinstance(command_parser, OneLineParser) else parser) \
            .unrecognized(extra)
    if run is None:
        parser.print_help()
        return 2
    if getattr(args, "verbose", False):
        _verbose(args)
    # pymodbus logs every refused connection and timeout itself, with retries and hex dumps;
    # the drivers turn each into one typed error, which is the one line a command prints.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    try:
        code = int(run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at exit
        return code
    except PivotdError as exc:
        print(f"pivotd {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return _closed_pipe()


def _verbose(args: argparse.Namespace) -> None:
    """INFO log lines on stderr; for ``run``, the daemon's own logging at INFO."""
    if args.command == "run":
        args.overrides = [*args.overrides, "logging.level=INFO"]
    elif args.command != "demo":  # the demo sets its daemon's level itself
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")


#: Exit status after the reader of our output went away (``pivotd ... | head``): what a
#: process killed by SIGPIPE reports to the shell (128 + 13).
CLOSED_PIPE_EXIT = 141


def _closed_pipe() -> int:
    """The reader closed stdout: no traceback, and no second error when Python flushes
    stdout at exit (point it at /dev/null, as the Python docs' SIGPIPE note suggests)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return CLOSED_PIPE_EXIT


if __name__ == "__main__":
    sys.exit(main())
