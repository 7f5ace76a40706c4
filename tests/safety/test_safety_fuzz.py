"""Safety as a property: random PLC command sequences, robot faults, lying vision, wrong
nominal TCPs and reloads; the independent oracle counts 0 unsafe moves and 0 motion after a
stop event (tests/safety/harness.py). benchmarks/safety_fuzz.py runs >= 10 000 sequences."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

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


class SafetyMachine(RuleBasedStateMachine):
    harness: Harness | None = None

    @initialize(seed=st.integers(0, 2**31 - 2), error=nominal_errors)
    def start(self, seed: int, error: tuple[float, float, float]) -> None:
        self.harness = Harness(seed, error)

    @rule(command=st.sampled_from(COMMANDS), job=st.integers(1, 4),
          ticks=st.integers(0, 100))
    def plc_command(self, command: int, job: int, ticks: int) -> None:
        assert self.harness is not None
        self.harness.command(command, job)  # type: ignore[arg-type]
        self.harness.wait(ticks)

    @rule(job=st.integers(1, 4), ticks=st.integers(0, 375))
    def start_job(self, job: int, ticks: int) -> None:
        assert self.harness is not None
        self.harness.start_job(job)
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
            self.harness.check()
            self.harness.close()


SafetyMachine.TestCase.settings = settings(
    max_examples=EXAMPLES, stateful_step_count=12, deadline=None,
    suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@pytest.mark.slow
def test_safety_fuzz() -> None:
    SafetyMachine.TestCase().runTest()
