"""Safety as a property: random PLC command sequences, robot faults, lying vision, wrong
nominal TCPs, a tool table whose mounted tool the PLC may misname, a second master (CLIs of
two hosts) racing the daemon, and reloads; the independent oracle counts 0 unsafe moves, 0
motion after a stop event, 0 moves from a start their guard never checked and 0 wrong-tool
jobs below the standoff (tests/safety/harness.py). benchmarks/safety_fuzz.py runs >= 10 000
sequences."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from pivotd.procedure.tool_table import ToolGeometry
from tests.safety.harness import (
    CAMERA_MODES,
    COMMANDS,
    CONFIG_VARIANTS,
    ROBOT_FAULTS,
    VISION_MODES,
    Harness,
)

EXAMPLES = int(os.environ.get("PIVOTD_FUZZ_EXAMPLES", "200"))

nominal_errors = st.one_of(
    st.tuples(*[st.floats(-2.0, 2.0)] * 3),  # a tool table a little off
    st.tuples(*[st.floats(-15.0, 15.0)] * 3),  # a wrong tool mounted
)


#: a tool table of 4 tools (lengths 40-200 mm, at least 10 mm apart; tip radii 0.2-2 mm),
#: which one is mounted, and how far it is off its table entry (mm)
tool_tables = st.tuples(
    st.lists(st.sampled_from(range(40, 201, 10)), min_size=4, max_size=4, unique=True),
    st.lists(st.sampled_from((0.2, 0.5, 1.0, 2.0)), min_size=4, max_size=4),
    st.integers(0, 3), st.tuples(*[st.floats(-0.5, 0.5)] * 3))


def table_of(lengths: list[int], radii: list[float]) -> tuple[ToolGeometry, ...]:
    return tuple(ToolGeometry(i + 1, (0.0, 0.0, -float(length)), radius)
                 for i, (length, radius) in enumerate(zip(lengths, radii, strict=True)))


class SafetyMachine(RuleBasedStateMachine):
    harness: Harness | None = None

    @initialize(seed=st.integers(0, 2**31 - 2), error=nominal_errors,
                table=st.one_of(st.none(), tool_tables))
    def start(self, seed: int, error: tuple[float, float, float],
              table: tuple[list[int], list[float], int, tuple[float, float, float]] | None
              ) -> None:
        if table is None:
            self.harness = Harness(seed, error)
        else:  # the mounted-tool dimension: the PLC names any tool of the table
            lengths, radii, mounted, off = table
            self.harness = Harness(seed, off, table=table_of(lengths, radii),
                                   mounted=mounted + 1)

    @rule(command=st.sampled_from(COMMANDS), job=st.integers(1, 4),
          ticks=st.integers(0, 100))
    def plc_command(self, command: int, job: int, ticks: int) -> None:
        assert self.harness is not None
        self.harness.command(command, job)  # type: ignore[arg-type]
        self.harness.wait(ticks)

    @rule(job=st.integers(1, 4), tool=st.integers(1, 4), ticks=st.integers(0, 375))
    def start_job(self, job: int, tool: int, ticks: int) -> None:
        assert self.harness is not None
        self.harness.start_job(job, tool if self.harness.table else 1)
        self.harness.wait(ticks)

    @rule(which=st.integers(0, 1), dz=st.floats(-20.0, 20.0), ticks=st.integers(0, 100))
    def cli_move(self, which: int, dz: float, ticks: int) -> None:
        # two masters racing: a CLI (of one of two hosts) against the daemon and each other
        assert self.harness is not None
        self.harness.cli_move(which, dz)
        self.harness.wait(ticks)

    @rule(kind=st.sampled_from((*ROBOT_FAULTS, "estop_now", "fault_now", "clear")),
          ticks=st.integers(0, 50))
    def robot_fault(self, kind: str, ticks: int) -> None:
        assert self.harness is not None
        self.harness.robot_fault(kind)
        self.harness.wait(ticks)

    @rule(ticks=st.integers(1, 75), after=st.integers(0, 75))
    def link_drop(self, ticks: int, after: int) -> None:
        assert self.harness is not None
        self.harness.drop_link(ticks)
        self.harness.wait(after)

    @rule(mode=st.sampled_from(VISION_MODES), camera=st.sampled_from(CAMERA_MODES))
    def vision(self, mode: str, camera: str) -> None:
        assert self.harness is not None
        self.harness.vision(mode)
        self.harness.camera(camera)

    @rule(variant=st.integers(0, len(CONFIG_VARIANTS) - 1))
    def sighup(self, variant: int) -> None:
        assert self.harness is not None
        self.harness.sighup(variant)

    @invariant()
    def safe(self) -> None:
        if self.harness is not None:
            self.harness.check()

    def teardown(self) -> None:
        if self.harness is not None:
            try:
                self.harness.check()
            finally:
                self.harness.close()


SafetyMachine.TestCase.settings = settings(
    max_examples=EXAMPLES, stateful_step_count=12, deadline=None,
    suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@pytest.mark.slow
def test_safety_fuzz() -> None:
    SafetyMachine.TestCase().runTest()
