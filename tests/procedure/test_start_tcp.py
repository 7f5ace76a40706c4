"""The pivot job's first TCP estimate: a re-calibration starts from the tool's last result
(its poses land within the accept band: no servo moves), a first calibration or
``start_tcp: nominal`` from the tool table's nominal TCP; a stored result that is wrong costs
servo moves, not accuracy."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import numpy as np
import pytest

from pivotd.procedure.config import ProcedureConfig
from pivotd.procedure.jobs import make_job
from tests.procedure.simcell import NOMINAL_TCP_MM, make_rig

pytestmark = pytest.mark.slow


def _run(config: ProcedureConfig, stored_offset_um: tuple[float, float, float] | None):
    """(true TCP mm, result) of a pivot job whose tool has a stored calibration at the true
    TCP plus ``stored_offset_um`` (None: no stored calibration)."""
    rig = make_rig()
    true = np.asarray(rig.cell.true_tcp_mm, float)
    tool = rig.tool
    if stored_offset_um is not None:
        stored = true + np.asarray(stored_offset_um) / 1000.0
        tool = replace(tool, tcp_mm=tuple(float(v) for v in stored))
    job = make_job(1, tool, rig.robot, rig.cameras, rig.setup, config)
    return true, asyncio.run(job.run(lambda p: None))


def _servo_moves(result) -> int:  # noqa: ANN001
    return sum(p["servo_moves"] for p in result.details["poses"])


def test_a_recalibration_starts_from_the_stored_tcp_and_needs_no_servo_move() -> None:
    _, first = _run(ProcedureConfig(), None)
    true, again = _run(ProcedureConfig(), (2.0, -1.5, 3.0))  # a few um of wear since
    assert first.details["start_tcp"] == "nominal"
    assert first.details["estimates"][0]["tcp_mm"] == pytest.approx(list(NOMINAL_TCP_MM))
    assert _servo_moves(first) >= 1  # the nominal TCP is 0.2-0.5 mm off in this scene
    assert again.details["start_tcp"] == "calibrated"
    assert again.details["estimates"][0]["how"] == "start: calibrated"
    assert np.linalg.norm(np.asarray(again.details["estimates"][0]["tcp_mm"]) - true) \
        == pytest.approx(np.linalg.norm([2.0, -1.5, 3.0]) / 1000.0, abs=1e-9)
    assert _servo_moves(again) == 0
    # (at most one move more: the sim's robot starts right below the nominal TCP's pre-pose,
    # so the first calibration's lift ends at its pre-pose; another start TCP's pre-pose is
    # a short move to the side from there)
    assert again.robot_moves <= first.robot_moves - _servo_moves(first) + 1
    assert again.image_pairs == first.image_pairs - _servo_moves(first)
    # the start only places the poses: the result is the measured one, not the stored one
    assert np.linalg.norm((np.asarray(again.tcp_mm) - true) * 1000.0) <= 2.0


def test_start_tcp_nominal_ignores_the_stored_calibration() -> None:
    config = replace(ProcedureConfig(), start_tcp="nominal")
    _, first = _run(config, None)
    _, again = _run(config, (0.0, 0.0, 0.0))
    assert again.details["start_tcp"] == "nominal"
    assert again.details["estimates"][0]["tcp_mm"] == pytest.approx(list(NOMINAL_TCP_MM))
    assert _servo_moves(again) == _servo_moves(first) >= 1


def test_a_wrong_stored_calibration_costs_servo_moves_not_accuracy() -> None:
    # 0.4 mm across the tool: another tool under the same number, or a bent one
    true, result = _run(ProcedureConfig(), (400.0, 0.0, 0.0))
    assert result.details["start_tcp"] == "calibrated"
    assert _servo_moves(result) >= 1
    assert np.linalg.norm((np.asarray(result.tcp_mm) - true) * 1000.0) <= 2.0


def test_a_stored_calibration_far_from_the_nominal_is_not_used(
        caplog: pytest.LogCaptureFixture) -> None:
    # 5 mm from the tool table's TCP (beyond tip_window.tcp_uncertainty_mm, 1.5 mm): the
    # entry describes another tool now; its stored result would put the tip far off
    config = ProcedureConfig()
    with caplog.at_level("WARNING", logger="pivotd.procedure"):
        rig_true, result = _run(config, (0.0, 0.0, 5000.0))
    assert result.details["start_tcp"] == "nominal"
    assert result.details["estimates"][0]["tcp_mm"] == pytest.approx(list(NOMINAL_TCP_MM))
    assert "stored calibration is" in caplog.text and "starting from the nominal" in caplog.text
    assert np.linalg.norm((np.asarray(result.tcp_mm) - rig_true) * 1000.0) <= 2.0
