"""The command line: usage errors are one line and exit code 2."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["locate", "--x-image", "a", "--y-image", "b", "--azimuth", "abc", "--tilt", "1"],
         "argument --azimuth: invalid float value: 'abc'"),
        (["robot"], "the following arguments are required"),
        (["nosuch"], "invalid choice: 'nosuch'"),
    ],
)
def test_usage_errors_are_one_line(argv: list[str], needle: str) -> None:
    done = subprocess.run([sys.executable, "-m", "pivotd", *argv], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], done.stderr


def test_help_lists_every_command() -> None:
    done = subprocess.run([sys.executable, "-m", "pivotd", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0
    for name in ("locate", "difference", "solve-tcp", "sim-cell", "robot", "camera",
                 "check-config", "run", "demo"):
        assert name in done.stdout


@pytest.mark.parametrize(("argv", "line"), [
    (["run", "--sett", "x"], "pivotd run: unrecognized arguments: --sett x; did you mean --set? "
     "(see pivotd run --help)"),
    (["robot", "status", "--cnfig", "a.yaml"], "pivotd robot status: unrecognized arguments: "
     "--cnfig a.yaml; did you mean --config? (see pivotd robot status --help)"),
    (["results", "--zzz"], "pivotd results: unrecognized arguments: --zzz (see pivotd results "
     "--help)"),
])
def test_an_unknown_option_is_blamed_on_its_command(argv: list[str], line: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from pivotd.cli import main

    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == [line]


def _commands():  # noqa: ANN202 - (name, parser) of every command and sub-command
    import argparse

    from pivotd.cli import build_parser

    def walk(name: str, parser: argparse.ArgumentParser):  # noqa: ANN202
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield name, parser
        for action in subs:
            for child_name, child in action.choices.items():
                yield from walk(f"{name} {child_name}".strip(), child)

    yield from walk("", build_parser())


def test_every_command_has_verbose_and_word_metavars() -> None:
    """``--verbose`` everywhere; every option taking a value shows a word for it (FILE, DIR,
    SECONDS, ...: set explicitly, never a single letter), a timeout its unit."""
    seen = []
    for name, parser in _commands():
        seen.append(name)
        options = {o: a for a in parser._actions for o in a.option_strings}
        assert "--verbose" in options, name
        for option, action in options.items():
            if action.nargs == 0 or action.choices or not option.startswith("--"):
                continue
            metavar = action.metavar
            assert isinstance(metavar, str) and len(metavar) > 1, (name, option, metavar)
            if option.endswith("timeout"):  # a duration says its unit
                assert metavar == "SECONDS", (name, option, metavar)
    assert {"run", "demo", "job", "robot status", "plc make-certs"} <= set(seen)


def test_verbose_shows_the_log_lines(monkeypatch, capsys) -> None:
    """``--verbose``: INFO lines on stderr (a logging handler at INFO); for ``run`` the
    daemon's own logging.level is raised to INFO whatever the config says."""
    import logging

    from pivotd import cli

    calls: list[dict] = []
    monkeypatch.setattr(logging, "basicConfig", lambda **kw: calls.append(kw))
    assert cli.main(["check-config", "--verbose"]) == 0
    assert calls and calls[0]["level"] == logging.INFO
    calls.clear()
    assert cli.main(["check-config"]) == 0
    assert calls == []
    seen: list[list[str]] = []
    monkeypatch.setattr("pivotd.daemon.service.run_service",
                        lambda path, overrides, factory: seen.append(list(overrides)) or 0)
    assert cli.main(["run", "--set", "logging.level=ERROR", "--verbose"]) == 0
    assert seen == [["logging.level=ERROR", "logging.level=INFO"]]
