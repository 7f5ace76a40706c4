"""check-config knows the cell: keep-outs over a tool at its reference pose or at home are
refused, implausible boxes are warned about, a keep-in without the approach standoff is
refused (exit 2, one line naming the key)."""

from __future__ import annotations

import pytest

from pivotd.cli import main


def _check(capsys: pytest.CaptureFixture[str], *sets: str) -> tuple[int, list[str], str]:
    args = ["check-config"]
    for s in sets:
        args += ["--set", s]
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines(), captured.out


def test_a_keep_out_over_the_stem_at_the_reference_pose_is_refused(
        capsys: pytest.CaptureFixture[str]) -> None:
    code, err, _ = _check(capsys, "calibration.safety.keep_out=[{name: fixture, min_mm: "
                                  "[-5, -5, 40], max_mm: [5, 5, 60]}]")
    assert code == 2
    assert err == ["pivotd check-config: calibration.safety.keep_out[0]: box 'fixture' covers "
                   "the flange or the stem of tool 1 at tool 1's reference pose (flange (0.0, "
                   "0.0, 120.0), tip (0.0, 0.0, 0.0) mm, with clearance_mm 4): no move would be "
                   "possible"]


def test_a_keep_out_over_the_flange_at_home_is_refused(
        capsys: pytest.CaptureFixture[str]) -> None:
    # tool 1 100 mm long: its reference pose has the flange at z 100, the simulated robot's
    # home (z 120) 20 mm higher, right under the box
    code, err, _ = _check(capsys, "tools.1.nominal_tcp_mm=[0, 0, -100]",
                          "calibration.safety.keep_out=[{name: cable duct, min_mm: "
                          "[-30, -30, 122], max_mm: [30, 30, 140]}]")
    assert code == 2 and len(err) == 1
    assert err[0].startswith("pivotd check-config: calibration.safety.keep_out[0]: box 'cable "
                             "duct' covers the flange or the stem of tool 1 at home (the "
                             "simulated robot's power-on position)"), err


def test_a_box_given_in_metres_is_refused_or_warned_about(
        capsys: pytest.CaptureFixture[str]) -> None:
    # camera x in metres: within a few mm of the reference point, so it holds it (clearance)
    code, err, _ = _check(capsys, "calibration.safety.keep_out=[{name: camera x, min_mm: "
                                  "[-0.037, -0.252, -0.037], max_mm: [0.037, -0.068, 0.037]}]")
    assert code == 2
    assert err == ["pivotd check-config: calibration.safety.keep_out[0]: box 'camera x' holds "
                   "the reference point [0.0, 0.0, 0.0] (every side below 5 mm: given in m or "
                   "cm?)"]
    code, err, out = _check(capsys, "calibration.safety.keep_out=[{name: clip, min_mm: "
                                    "[100, 100, 100], max_mm: [100.5, 100.2, 100.1]}, "
                                    "{name: far, min_mm: [900, 900, 900], max_mm: [950, 950, "
                                    "950]}]")
    assert code == 0 and out.startswith("ok")
    assert err == [
        "warning: calibration.safety.keep_out[0]: box 'clip' is 0.5 x 0.2 x 0.1 mm, every side "
        "below 5 mm: given in m or cm?",
        "warning: calibration.safety.keep_out[1]: box 'far' (900.0, 900.0, 900.0) .. (950.0, "
        "950.0, 950.0) mm is entirely outside what the robot can reach with any tool, (-320.0, "
        "-320.0, -320.0) .. (320.0, 320.0, 320.0) mm: given in m or cm?"]


def test_a_keep_in_without_the_approach_standoff_is_refused(
        capsys: pytest.CaptureFixture[str]) -> None:
    # tools 120 and 20 mm: a job for tool 2 stops with the flange 100 mm higher than its first
    # pose (tool 1's tip at the reference point), its own tip 100 mm above the point, and
    # comes from 10 mm above that: a keep-in 80 mm high does not hold it
    code, err, _ = _check(capsys, "tools={1: {nominal_tcp_mm: [0, 0, -120]}, 2: "
                                  "{nominal_tcp_mm: [0, 0, -20]}}",
                          "calibration.safety.keep_in={shape: box, min_mm: [-44, -44, -19], "
                          "max_mm: [44, 44, 80]}")
    assert code == 2
    assert err == ["pivotd check-config: calibration.safety.keep_in: does not contain the "
                   "approach standoff of tool 2: its tip 100 mm above the reference point "
                   "(where tool 1's tip would be at it) plus approach_clearance_mm 10, at "
                   "(0.0, 0.0, 110.0) mm"]
    code, _, _ = _check(capsys, "tools={1: {nominal_tcp_mm: [0, 0, -120]}, 2: "
                                "{nominal_tcp_mm: [0, 0, -20]}}")
    assert code == 0  # the default keep-in (149 mm high) holds it
