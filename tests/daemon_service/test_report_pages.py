"""report pictures and pages a person can read without the code.

Overlay headers (tool, pose, status, PASS/FAIL), the mm scale bar, no empty area below the
crop; residuals.png's panels (what is plotted, units, the quality limits, a legend); the
index.html page rendered from summary.json (new fields appear, text is escaped); a failed
job's report keeps its pictures and the journal's final line names it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pivotd.daemon.report_context import OverlayContext, overlay_context
from pivotd.daemon.report_html import render_index
from pivotd.daemon.report_plot import residual_figure, residual_panels
from pivotd.daemon.reports import (
    FAIL_COLOUR,
    HEADER_HEIGHT,
    PANEL_WIDTH,
    PASS_COLOUR,
    draw_overlay,
)
from pivotd.procedure.measure import ViewCircle
from pivotd.procedure.overlay import make_overlay

PIVOT_RECORD = {
    "seq": 3, "code": 0, "job": "pivot-calibration", "job_id": 1, "tool_id": 1,
    "time": 1797271873, "message": "ok", "tcp_mm": [0.23, -0.17, -120.62], "rms_mm": 0.00017,
    "max_mm": 0.00023, "poses_used": 3, "duration_s": 12.5,
    "details": {
        "correct_within_mm": 0.01, "residual_correction": True,
        "orientations_deg": [[0, 0], [-125.22, 0], [-29.84, 45]],
        "poses": [
            {"pose": 1, "azimuth_deg": 0.0, "tilt_deg": 0.0, "residual_mm": [0, 0, 0]},
            {"pose": 2, "azimuth_deg": -125.22, "tilt_deg": 0.0,
             "residual_mm": [0.0003, -0.0023, 0.0048],
             "servo_iterations": [{"iteration": 0, "residual_mm": [-0.502, 0.085, -0.0027]}]},
            {"pose": 3, "azimuth_deg": -29.84, "tilt_deg": 45.0,
             "residual_mm": [-0.0004, -0.0007, 0.0006]},
        ],
        "solution": {"distances_mm": [0.0002, 0.00014, 0.00016], "rms_3d_mm": 0.00017},
        "quality_gate": {"rms_3d_mm": 0.00017, "max_rms_mm": 0.01,
                         "max_distance_limit_mm": 0.025},
    },
}


def _overlay(height: int = 120, width: int = 160):
    grey = np.full((height, width), 200, np.uint8)
    grey[30:90, 40:100] = 20
    circle = ViewCircle((70.0, 60.0), (40.0, 60.0), 30.0, "poly", {"poly": 0.95})
    return make_overlay(grey, circle, None, "pose02_it1 x-image")


def test_overlay_context_names_tool_pose_and_status() -> None:
    ctx = overlay_context("pose02_it0_x", PIVOT_RECORD, {1: "stylus 1 mm"}, {"x": 359.774})
    assert ctx == OverlayContext(
        tool="tool 1 'stylus 1 mm'",
        pose="pose 2 of 3: azimuth -125.22 deg, tilt 0.00 deg",
        status="servo iteration 0: offset (-502.0, +85.0, -2.7) µm, outside +-10 µm: moved "
               "again",
        verdict=True, verdict_text="job ok, RMS 0.17 µm", ppmm=359.774)
    final = overlay_context("pose02_it1_y", PIVOT_RECORD, None, {"x": 1.0, "y": 250.0})
    assert final.status == ("servo iteration 1: offset (+0.3, -2.3, +4.8) µm, within +-10 µm: "
                            "accepted")
    assert final.tool == "tool 1" and final.ppmm == 250.0
    ref = overlay_context("pose01_reference_x", PIVOT_RECORD)
    assert ref.status == "reference image: the later images are measured against it"
    # a failed job has no pose list: the pose comes from the joints kept with the image
    failed = {"code": 202, "tool_id": 1, "message": "robot 'robot': move seq 3 not in position",
              "details": {}}
    ctx = overlay_context("pose02_it0_x", failed, pose_deg=(-125.22, 0.0))
    assert ctx.pose == "pose 2: azimuth -125.22 deg, tilt 0.00 deg"
    assert ctx.verdict is False and ctx.verdict_text == "job failed, error 202"
    assert ctx.status == "taken before the job failed: robot 'robot': move seq 3 not in position"


def test_header_marks_pass_and_fail() -> None:
    record = _overlay()
    plain = draw_overlay(record)
    ok = draw_overlay(record, OverlayContext(tool="tool 1", pose="pose 2", verdict=True,
                                             verdict_text="job ok"))
    bad = draw_overlay(record, OverlayContext(tool="tool 1", verdict=False,
                                              verdict_text="job failed, error 202"))
    assert ok.shape[0] == plain.shape[0] + HEADER_HEIGHT and ok.shape[1] == plain.shape[1]
    assert np.array_equal(ok[HEADER_HEIGHT:], plain)  # the header is added above, nothing else

    def badge(img: np.ndarray, colour: tuple[int, int, int]) -> int:
        band = img[:HEADER_HEIGHT, -200:].astype(int)
        return int(np.all(np.abs(band - colour) <= 2, axis=2).sum())

    assert badge(ok, PASS_COLOUR) > 3000 and badge(ok, FAIL_COLOUR) == 0
    assert badge(bad, FAIL_COLOUR) > 3000 and badge(bad, PASS_COLOUR) == 0


def test_scale_bar_is_the_length_it_says() -> None:
    record = _overlay()
    ppmm = 100.0
    out = draw_overlay(record, OverlayContext(ppmm=ppmm))[HEADER_HEIGHT:]
    view = out[:, PANEL_WIDTH:]
    factor = view.shape[1] / record.image.shape[1]  # the crop is enlarged to the panel
    px_per_mm = ppmm * factor
    # a 1-2-5 length, the longest within 0.3 of the view's width
    expected_mm = 0.2 if 0.2 <= 0.3 * view.shape[1] / px_per_mm < 0.5 else None
    assert expected_mm is not None
    white = np.all(view >= 250, axis=2)
    cols = np.nonzero(white[view.shape[0] - 14])[0]  # the bar's middle row
    assert cols.min() == 12
    assert cols.max() - cols.min() == round(expected_mm * px_per_mm)


def test_short_crop_is_enlarged_not_padded_with_grey() -> None:
    record = _overlay()
    ch, cw = record.image.shape
    out = draw_overlay(record)
    view = out[:, PANEL_WIDTH:]
    factor = view.shape[1] / cw
    assert 2.0 < factor <= 4.0 and abs(view.shape[0] - ch * factor) <= 1
    assert view.shape[0] == out.shape[0]
    # no row of the view is the panel's grey (40): the picture fills the height
    assert not np.any(np.all(view == 40, axis=(1, 2)))
    # the frame's dark square (x 40..99, y 30..89) lands where the enlargement puts it
    ox, oy = record.origin_px
    inside = view[int((60 - oy) * factor), int((70 - ox) * factor)]
    outside = view[int((25 - oy) * factor), int((35 - ox) * factor)]
    assert int(inside.max()) < 40 and int(outside.min()) > 80


def test_residual_panels_of_a_pivot_calibration() -> None:
    fit, servo = residual_panels(PIVOT_RECORD)
    assert fit.labels == ["1", "2", "3"] and fit.y_label == "distance (µm)"
    assert fit.series == {"distance": pytest.approx([0.2, 0.14, 0.16])}
    assert [(round(lim.value, 6), lim.label) for lim in fit.limits] == [
        (0.17, "RMS of these distances 0.17 µm"),
        (10.0, "RMS limit 10 µm (calibration.quality.max_rms_mm)"),
        (25.0, "distance limit 25 µm (calibration.quality.max_distance_mm)")]
    assert servo.y_label == "offset, robot base frame (µm)"
    assert servo.series["z"] == pytest.approx([0.0, 4.8, 0.6])
    assert [(lim.value, lim.style) for lim in servo.limits] == [(10.0, "band")]
    assert "no solve distance" not in fit.title and "pose (1 = reference)" == fit.x_label


def test_residual_panels_of_the_other_jobs() -> None:
    verify = {"job_id": 2, "details": {"offsets_mm": [0.001, 0.004], "max_offset_limit_mm": 0.005,
                          "rms_offset_mm": 0.0029, "poses": [{"pose": 1}]}}
    (panel,) = residual_panels(verify)
    assert panel.labels == ["2", "3"] and panel.series["offset"] == pytest.approx([1.0, 4.0])
    assert [lim.label for lim in panel.limits] == ["RMS 2.90 µm",
                                                   "limit 5 µm (verify.max_offset_mm)"]
    m = np.hstack([np.eye(3) / 360.0, np.zeros((3, 1))])
    cam = np.array([[360.0, 0, 0], [0, 720.0, 0]])
    rob = cam @ m[:, :3].T + np.array([[0.001, 0, 0], [0, 0, -0.002]])
    c2r = {"job_id": 3, "details": {"matrix": m.tolist(), "rms_mm": 0.0011, "points": [
        {"camera_px": c.tolist(), "robot_mm": r.tolist()} for c, r in zip(cam, rob, strict=True)]}}
    (panel,) = residual_panels(c2r)
    assert panel.series["x"] == pytest.approx([1.0, 0.0])
    assert panel.series["z"] == pytest.approx([0.0, -2.0])
    pairs = [[10, 20, 180, 30, 40, 180], [12, 20, 180, 30, 44, 180]]
    repeatability = {"job_id": 4, "details": {"pairs": pairs, "std_px": [1.0],
                                               "std_um": [2.78]}}
    (panel,) = residual_panels(repeatability)
    assert panel.series["x-image centre x"] == pytest.approx([-2.78, 2.78])
    assert panel.y_label == "deviation (µm)"
    assert residual_panels({"details": {}}) == []
    # the record's job decides, not the shape of its details: a repeatability record that
    # also holds grid points is plotted as centre deviations, an unknown job not at all
    mixed = {**repeatability, "details": {**repeatability["details"], **c2r["details"]}}
    (panel,) = residual_panels(mixed)
    assert panel.y_label == "deviation (µm)"
    assert residual_panels({**c2r, "job_id": 99}) == []


def test_residual_figure_is_drawn() -> None:
    img = residual_figure(PIVOT_RECORD)
    assert img is not None and img.dtype == np.uint8 and img.shape[2] == 3
    assert img.shape[1] == 1150 and img.shape[0] > 600
    # the red limit lines are there (matplotlib draws them in LIMIT_COLOUR #c0392b = BGR)
    red = np.all(np.abs(img.astype(int) - (0x2B, 0x39, 0xC0)) <= 10, axis=2)
    assert red.sum() > 1000
    assert residual_figure({"details": {}}) is None


def test_index_html_shows_everything_and_new_fields() -> None:
    summary = {**PIVOT_RECORD, "report": "r1", "tcp_u95_mm": 0.0012,
               "tcp_sigma_mm": [0.0004, 0.0005, 0.0003],
               "plausibility": {"checked": True, "note": "<script>x</script>"},
               "files": ["pose01_reference_x.png", "pose01_reference_y.png", "pose02_it0_x.png",
                         "residuals.png", "index.html"]}
    page = render_index(summary, {1: "stylus 1 mm"})
    assert "<h1>pivot-calibration, tool 1 &#x27;stylus 1 mm&#x27;, seq 3" in page
    assert '<span class="badge pass">PASS</span>' in page
    assert "(0.2300, -0.1700, -120.6200) mm" in page
    assert "1.200 µm" in page and "(0.400, 0.500, 0.300) µm" in page
    assert '<img src="residuals.png"' in page
    assert page.count('<div class="pair">') == 2  # pose01 x+y, pose02 x
    assert 'alt="pose01_reference x-image"' in page and 'alt="pose01_reference y-image"' in page
    assert "<h2>Other fields</h2>" in page and "plausibility" in page
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert "servo_iterations" in page  # the details tree, generically
    # before the uncertainty exists: n/a, not a number
    bare = render_index({**PIVOT_RECORD, "files": []})
    assert bare.count('<span class="muted">n/a</span>') >= 2
    assert "No pictures were taken." in bare


def test_index_html_headline_counts_the_tip_windows() -> None:
    details = {**PIVOT_RECORD["details"],
               "tip_window": {"windowed": 12, "fallbacks": 2, "full_frame": 6,
                              "delivered_mpx": 112.27, "delivered_fraction": 0.3571},
               "phase_s": {"moving": 2.4, "settling": 0.0, "grabbing": 0.02,
                           "computing": 0.3125, "waiting": 0.06, "other": 0.15}}
    page = render_index({**PIVOT_RECORD, "details": details, "files": []})
    assert ("<th>views: in a tip window / fallbacks to the full frame / full frame</th>"
            '<td><span class="num">12 / 2 / 6</span></td>') in page
    assert ('<span class="num">2.400 / 0.000 / 0.020 / 0.312 / 0.060 / 0.150 s</span>'
            in page)
    assert ("<th>pixels the cameras delivered (of whole frames)</th>"
            '<td><span class="num">112.3 Mpx (36 %)</span></td>') in page


def test_index_html_of_a_failure_explains_it() -> None:
    summary = {"code": 403, "job": "verify", "tool_id": 2, "seq": 9,
               "message": "verify: the stored TCP is off by up to 31.0 um",
               "details": {"max_offset_mm": 0.031, "max_offset_limit_mm": 0.005}, "files": []}
    page = render_index(summary)
    assert '<span class="badge fail">FAIL, error 403</span>' in page
    assert ("<b>Why it failed (error 403):</b> verify: the stored TCP is off by up to 31.0 um"
            in page)
    assert "max_offset_limit_mm" in page and "0.005" in page


def test_failed_job_report_keeps_its_pictures_and_the_journal_names_it(
        tmp_path: Path, caplog) -> None:
    """The Service's on_result for a failure (no JobResult): the pictures the job kept until
    it failed are in the report, and the final journal line names the report."""
    from pivotd.config import load_config
    from pivotd.daemon.service import Service

    repo = Path(__file__).resolve().parents[2]
    config = load_config(repo / "config" / "pivotd.yaml",
                         [f"state_dir={tmp_path / 'state'}",
                          f"sim.scene={repo / 'config' / 'scenes' / 'fast.yaml'}"])
    service = Service(config)
    service.store = SimpleNamespace()  # on_result only needs it to exist for a failure
    # four frames (a frame kept twice would be written once: reports.write_report)
    base = _overlay()
    overlays = [dataclasses.replace(base, image=base.image + i) for i in range(4)]
    service._last_job = SimpleNamespace(report_images=dict(zip(
        ("pose01_reference_x", "pose01_reference_y", "pose02_it0_x", "pose02_it0_y"),
        overlays, strict=True)))
    record = {"seq": 4, "code": 202, "job": "pivot-calibration", "job_id": 1, "tool_id": 1,
              "time": 1797271873, "message": "robot 'robot': move seq 3 not in position",
              "details": {}, "duration_s": 40.4}
    caplog.set_level(logging.INFO, logger="pivotd")
    asyncio.run(service.on_result(record, None))
    (folder,) = service.reports_written
    assert sorted(p.name for p in folder.iterdir()) == [
        "index.html", "pose01_reference_x.png", "pose01_reference_y.png", "pose02_it0_x.png",
        "pose02_it0_y.png", "summary.json"]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["code"] == 202 and "pose02_it0_x.png" in summary["files"]
    lines = [r.getMessage() for r in caplog.records if r.name == "pivotd.service"]
    assert lines[-1] == (f"job pivot-calibration tool 1 (seq 4) FAILED with error 202: robot "
                         f"'robot': move seq 3 not in position (40.4 s); report {folder}")
    assert caplog.records[-1].levelno == logging.ERROR


def test_the_u95_gate_is_drawn_and_the_notes_say_what_is_there() -> None:
    """The limit a calibration really passes on, u95 <= calibration.quality.max_u95_mm, is a
    panel with its line; with no RMS/distance limit set (the default) the fit panel does not
    speak of red lines it does not draw; a 403 (only the gate's figures) still gets it."""
    gate = {"rms_3d_mm": 0.00017, "max_rms_mm": None, "max_distance_limit_mm": None,
            "max_u95_mm": 0.05, "tcp_u95_mm": 0.0021, "tcp_sigma_mm": [0.0007, 0.0007, 0.0008]}
    record = {**PIVOT_RECORD, "tcp_u95_mm": 0.0021, "tcp_sigma_mm": [0.0007, 0.0007, 0.0008],
              "details": {**PIVOT_RECORD["details"], "quality_gate": gate}}
    fit, _servo, u95 = residual_panels(record)
    assert not [lim for lim in fit.limits if lim.style == "limit"]
    assert "red lines" not in fit.note and "judged on u95" in fit.note
    assert u95.labels == ["1 sigma x", "1 sigma y", "1 sigma z", "u95"]
    assert u95.series["uncertainty"] == pytest.approx([0.7, 0.7, 0.8, 2.1])
    assert [(lim.value, lim.label) for lim in u95.limits] == [
        (50.0, "quality gate 50 µm (calibration.quality.max_u95_mm)")]
    assert u95.title.startswith("uncertainty: u95 2.10 µm <= the quality gate 50 µm: PASS")
    refused = {"job_id": 1, "code": 403, "tcp_u95_mm": 0.081, "details": {
        "quality_gate": {**gate, "tcp_u95_mm": 0.081}}}
    (panel,) = residual_panels(refused)
    assert panel.title.startswith("uncertainty: u95 81.00 µm > the quality gate 50 µm: FAIL")
    img = residual_figure(refused)
    assert img is not None  # a failed calibration's report has its residuals.png
    red = np.all(np.abs(img.astype(int) - (0x2B, 0x39, 0xC0)) <= 10, axis=2)
    assert red.sum() > 300


def _ink_at_the_centre(draw) -> int:  # noqa: ANN001 - draw(image) puts a "0" on it
    img = np.full((90, 70, 3), 255, np.uint8)
    draw(img)
    ink = img[:, :, 0] < 128
    ys, xs = np.nonzero(ink)
    cy, cx = (ys.min() + ys.max()) // 2, (xs.min() + xs.max()) // 2
    return int(ink[cy - 4:cy + 5, cx - 3:cx + 4].sum())


def test_overlay_text_has_an_open_zero_and_a_micro_sign() -> None:
    """OpenCV's Hershey zero is slashed ("0.2 mm" reads "Ø.2 mm"): the report's text font
    has an open zero (no ink at its centre) and draws the µ of µm."""
    import cv2

    from pivotd.procedure.overlay_text import put_text, text_size

    hershey = _ink_at_the_centre(lambda img: cv2.putText(
        img, "0", (8, 80), cv2.FONT_HERSHEY_SIMPLEX, 2.5, (0, 0, 0), 2, cv2.LINE_AA))
    assert hershey > 10  # the oracle: a slashed zero has ink where an open one has none
    assert _ink_at_the_centre(lambda img: put_text(img, "0", (8, 80), 2.5, (0, 0, 0))) == 0
    micro = np.full((40, 40, 3), 255, np.uint8)
    put_text(micro, "µ", (5, 30), 1.0, (0, 0, 0))
    assert (micro < 128).any()
    assert text_size("0.2 mm", 0.5)[0] > text_size("0", 0.5)[0] > 0


def test_the_tool_health_section_shows_figures_changes_limits_and_verdict() -> None:
    from pivotd.daemon.report_html import render_index

    health = {"tip_radius_um": 497.1, "tip_radius_u95_um": 0.5,
              "out_of_roundness_um": 12.0, "out_of_roundness_u95_um": 0.2,
              "ball_offset_um": 1.0, "ball_offset_u95_um": 0.1, "stem_angle_deg": 0.01,
              "stem_angle_u95_deg": 0.03,
              "change_since_first": {"tip_radius_um": {"change": -2.9, "u95": 0.7}},
              "verdict": {"in_spec": False, "code": 420, "message": "out-of-roundness 12 um",
                          "limits": {"out_of_roundness_um": 5.0},
                          "out": [{"figure": "out_of_roundness_um"}]}}
    page = render_index({"code": 0, "job": "pivot-calibration", "tool_id": 1, "seq": 3,
                         "health": health})
    assert "<h2>Tool health</h2>" in page
    assert "TOOL OUT OF SPECIFICATION, code 420" in page
    assert "497.10" in page and "-2.90" in page and "&plusmn;" in page
    assert page.count('<span class="badge fail">OUT</span>') == 1
    # no health: no section
    assert "Tool health" not in render_index({"code": 0, "job": "verify", "tool_id": 1})


def test_report_worker_draws_without_the_jobs_the_vision_or_scipy(tmp_path: Path) -> None:
    """The report process (warm-up, then a report with the job's plot kind given by the
    daemon) never imports the jobs, the vision or scipy: ~50 MB of its memory."""
    import subprocess
    import sys

    (tmp_path / "record.json").write_text(json.dumps(PIVOT_RECORD))
    script = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "import pivotd.daemon.warmup as w\n"
        "w.warm_report_process()\n"
        "from pivotd.daemon.reports import write_report\n"
        f"base = Path({str(tmp_path)!r})\n"
        "record = json.loads((base / 'record.json').read_text())\n"
        "folder = write_report(base / 'reports', record, None, series='pose_residuals')\n"
        "assert (folder / 'residuals.png').is_file()\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'sklearn')\n"
        "               or m.startswith(('pivotd.procedure.jobs', 'pivotd.vision')))\n"
        "print(json.dumps(heavy))\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
