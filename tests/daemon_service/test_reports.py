"""Report folders and the pure drawing helpers (numbers checked on the pixels)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pivotd.daemon.reports import (
    CIRCLE,
    PANEL_WIDTH,
    REFERENCE,
    draw_overlay,
    lane_offset_px,
    method_colour,
    report_folder_name,
    write_report,
)
from pivotd.drivers.sim.render import ImagingConditions, ToolShape, render_pair
from pivotd.procedure.base import JobResult
from pivotd.procedure.measure import ViewCircle
from pivotd.procedure.overlay import MethodOverlay, OverlayImage, make_overlay
from pivotd.procedure.vision_measurer import _circle
from pivotd.vision import ALL_METHODS, locate


def _colour_at(img: np.ndarray, x: int, y: int, colour: tuple[int, int, int], r: int = 1) -> bool:
    patch = img[y - r:y + r + 1, x - r:x + r + 1].reshape(-1, 3).astype(int)
    return bool(np.any(np.all(np.abs(patch - np.array(colour)) <= 60, axis=1)))


def _mask(img: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(colour)) <= tol, axis=2)


@pytest.fixture(scope="module")
def located():
    """A rendered stylus (x view), located: (image, truth, ViewMeasurement)."""
    rv = render_pair(ToolShape(), (0.01, -0.02, 0.0), 30.0, 20.0,
                     ImagingConditions(second_object=True), rng=np.random.default_rng(4))[0]
    return rv.image, rv.truth, locate(rv.image, "x", 30.0, 20.0)


def test_overlay_draws_each_method_on_its_lane_outside_the_true_edge(located) -> None:
    image, truth, m = located
    # a reference 3 px to the right and 2 px down: its circle separates from the fitted one
    ref = ViewCircle((truth.centre_px[0] + 3.0, truth.centre_px[1] + 2.0),
                     (truth.bottom_px[0] + 3.0, truth.bottom_px[1] + 2.0), truth.radius_px,
                     "poly")
    record = make_overlay(image, _circle(m), ref, "pose02 x-image")
    before = record.image.copy()
    out = draw_overlay(record, max_enlarge=1.0)  # 1 px per frame px: the geometry below
    assert np.array_equal(record.image, before)  # pure: the record is untouched
    ch, cw = record.image.shape
    assert out.dtype == np.uint8 and out.shape[1] == PANEL_WIDTH + cw and out.shape[0] >= ch
    assert ch * cw < 600 * 600  # a crop, not the frame
    crop = out[:ch, PANEL_WIDTH:]
    ox, oy = record.origin_px
    cx, cy = truth.centre_px[0] - ox, truth.centre_px[1] - oy
    yy, xx = np.mgrid[:ch, :cw]
    dist = np.hypot(xx - cx, yy - cy) - truth.radius_px  # signed, px from the true edge
    assert [mo.name for mo in record.methods] == list(ALL_METHODS)
    for i, mo in enumerate(record.methods):
        mask = _mask(crop, method_colour(mo.name), 12)  # dot centres (not AA blends)
        lane = lane_offset_px(i)
        assert mask.sum() > 200, mo.name
        # every pixel of the method's colour is on its lane: the true edge + the lane offset
        assert np.abs(dist[mask] - lane).max() <= 2.5, (mo.name, np.abs(dist[mask] - lane).max())
        # and the lane follows the points the method kept: each kept point has a dot there
        kept = mo.selected_px - (ox, oy)
        d = kept - (cx, cy)
        at = kept + d / np.hypot(d[:, 0], d[:, 1])[:, None] * lane
        hits = mask[np.rint(at[:, 1]).astype(int), np.rint(at[:, 0]).astype(int)]
        assert hits.mean() > 0.95, (mo.name, hits.mean())
    # the reference circle: red pixels on it, away from the fitted circle's side
    red = _mask(crop, REFERENCE, 60)
    rdist = np.hypot(xx - cx - 3.0, yy - cy - 2.0) - truth.radius_px
    at_centre = np.hypot(xx - cx - 3.0, yy - cy - 2.0) <= 6.0  # the centre's x
    assert red.sum() > 300 and np.all(((np.abs(rdist) < 13.0) | at_centre)[red])  # ring, its x
    assert np.mean(np.abs(rdist[red]) <= 1.0) > 0.8
    apart = red & (np.abs(dist) > 1.5) & (np.abs(rdist) <= 1.0)  # off the fitted circle
    assert apart.sum() > 100
    # the fitted (green) circle on the true circle; its bottom cross at the true bottom
    green = _mask(crop, CIRCLE, 60)
    ring = green & (np.abs(rdist) > 1.5) & ~(np.hypot(xx - cx, yy - cy) <= 6.0)
    assert ring.sum() > 100 and np.mean(np.abs(dist[ring]) <= 1.0) > 0.9
    bx, by = int(round(truth.bottom_px[0] - ox)), int(round(truth.bottom_px[1] - oy))
    assert green[by, bx - 9: bx + 10].sum() >= 10  # the cross's horizontal arm
    # the tip edge: near-white pixels only on the true edge
    # (all three channels above the dimmed background's 140: not a method colour, not green)
    assert int(crop[~green].min(axis=1).max()) > 150
    white = crop.min(axis=2) > 150
    assert white.sum() > 300 and np.abs(dist[white]).max() <= 1.5
    assert 0.5 * len(m.tip_points_px) < white.sum() < 3 * len(m.tip_points_px)
    # the legend: every method's swatch, the winner's name in green
    panel = out[:, :PANEL_WIDTH]
    rows = []
    for mo in record.methods:
        swatch = np.nonzero(_mask(panel[:, 8:21], method_colour(mo.name), 5).all(axis=1))[0]
        assert len(swatch) >= 10, mo.name
        rows.append(int(swatch.mean()))
    assert rows == sorted(rows)  # in the config's order, top to bottom
    for mo, row in zip(record.methods, rows, strict=True):
        name_green = _mask(panel[row - 7:row + 7, 26:100], CIRCLE, 30).sum()
        assert (name_green > 10) == (mo.name == m.method), mo.name
    # the zoom of the bottom under the legend: green and red there too
    zoom = panel[rows[-1] + 150:]
    assert _mask(zoom, CIRCLE, 60).sum() > 100 and _mask(zoom, REFERENCE, 60).sum() > 100


def test_overlay_without_measurement_details_and_thumbnail() -> None:
    grey = np.full((300, 400), 200, np.uint8)
    circle = ViewCircle((200.0, 150.0), (160.0, 150.0), 40.0, "raw", {"raw": 0.9})
    record = make_overlay(grey, circle)
    assert record.methods == (MethodOverlay("raw", 0.9),) and record.contour_px is None
    out = draw_overlay(record, max_enlarge=1.0)
    ox, oy = record.origin_px
    assert _colour_at(out, int(PANEL_WIDTH + 240 - ox), int(150 - oy), CIRCLE)
    thumb = make_overlay(np.zeros((400, 800), np.uint8), None)
    assert thumb.image.shape == (100, 200) and thumb.scale == 0.25
    assert draw_overlay(thumb, max_enlarge=1.0).shape[1] == PANEL_WIDTH + 200
    bgr = draw_overlay(OverlayImage(np.zeros((50, 60, 3), np.uint8), reference_px=(30, 25, 10),
                                    reference_bottom_px=(20, 25)), max_enlarge=1.0)
    assert _colour_at(bgr, PANEL_WIDTH + 39, 26, REFERENCE, 1)  # a dash at angle 0


def test_write_report_folder(tmp_path: Path) -> None:
    from pivotd.daemon.report_context import overlay_context

    grey = np.full((120, 160), 200, np.uint8)
    record = {"seq": 7, "code": 0, "job_id": 1, "job": "pivot-calibration", "tool_id": 2,
              "time": 1797271873, "tcp_mm": [0.1, 0.2, -120.0],
              "details": {"poses": [{"pose": 1, "residual_mm": [0.001, 0, 0]}],
                          "value": np.float64(1.5)}}
    overlay = make_overlay(grey, ViewCircle((80.0, 60.0), (50.0, 60.0), 30.0, "poly"))
    result = JobResult(job="pivot-calibration", tool_id=2,
                       report_images={"pose01_x": overlay,
                                      "pose01 y/odd": np.zeros((10, 10, 3), np.uint8)})
    folder = write_report(tmp_path / "rep", record, result, ppmm={"x": 360.0},
                          tool_names={2: "cone"})
    assert folder.name == report_folder_name(1797271873, "pivot-calibration", 2)
    assert folder.name == "20261214-181113-pivot-calibration-tool2"
    assert sorted(p.name for p in folder.iterdir()) == [
        "index.html", "pose01-y-odd.png", "pose01_x.png", "residuals.png", "summary.json"]
    written = cv2.imread(str(folder / "pose01_x.png"))
    context = overlay_context("pose01_x", record, {2: "cone"}, {"x": 360.0})
    assert np.array_equal(written, draw_overlay(overlay, context))
    assert cv2.imread(str(folder / "pose01-y-odd.png")).shape == (10, 10, 3)  # as it is
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["seq"] == 7 and summary["details"]["value"] == 1.5
    assert summary["files"] == ["pose01_x.png", "pose01-y-odd.png", "residuals.png",
                                "index.html"]
    # the same second again: a new folder, not an overwrite; a failure without pictures:
    # the summary and its page
    second = write_report(tmp_path / "rep", {**record, "code": 403, "details": {}}, None)
    assert second.name == folder.name + "-2"
    assert sorted(p.name for p in second.iterdir()) == ["index.html", "summary.json"]


@pytest.mark.slow
def test_pivot_calibration_on_the_sim_cell_writes_one_overlay_per_image(tmp_path: Path) -> None:
    import asyncio

    from pivotd.procedure.config import ProcedureConfig
    from pivotd.procedure.jobs import make_job
    from tests.procedure.simcell import make_rig

    rig = make_rig()
    job = make_job(1, rig.tool, rig.robot, rig.cameras, rig.setup, ProcedureConfig())
    result = asyncio.run(job.run(lambda p: None))
    record = {"job_id": 1, "job": result.job, "tool_id": result.tool_id, "time": 1797271873,
              "code": 0, "details": result.details}
    folder = write_report(tmp_path, record, result)
    poses = result.details["poses"]
    # one overlay per grabbed image: every servo iteration of a pose has its own pair
    # (pose02_it0_x, pose02_it1_x, ...); the history holds the earlier iterations' vision
    visions: dict[str, dict] = {f"pose01_reference_{v}": poses[0]["vision"][v] for v in "xy"}
    for p in poses[1:]:
        earlier = p.get("servo_iterations", [])
        assert [it["iteration"] for it in earlier] == list(range(p["servo_moves"]))
        for it in earlier:
            for v in "xy":
                visions[f"pose{p['pose']:02d}_it{it['iteration']}_{v}"] = it["vision"][v]
        for v in "xy":
            visions[f"pose{p['pose']:02d}_it{p['servo_moves']}_{v}"] = p["vision"][v]
    images = sorted(visions)
    assert len(images) == 2 * result.image_pairs == 20  # 10 pairs: 20 overlays
    assert {"pose02_it0_x", "pose02_it1_x"} <= set(images)  # pose 2 needs one servo move
    files = sorted(p.name for p in folder.glob("*.png"))
    assert files == sorted([f"{n}.png" for n in images] + ["residuals.png"])
    assert (folder / "index.html").is_file()
    # bounded: each overlay is a crop holding the whole sphere arc the vision used (up to
    # +-150 deg on a ball on a stem), enlarged to the legend's height (at most 4x);
    # under 0.6 MB per image (+ the plot and the page)
    sizes = {p.name: p.stat().st_size for p in folder.iterdir()}
    assert max(v for k, v in sizes.items() if k.startswith("pose")) < 600_000
    assert sum(sizes.values()) < 600_000 * len(images) + 300_000
    for name in images:
        rec = result.report_images[name]
        assert isinstance(rec, OverlayImage), name
        pose = int(name[4:6])
        vision = visions[name]
        assert rec.winner == vision["method"]
        # the legend's fit values are the history's (own fit at the reference, else vs reference)
        assert [m.name for m in rec.methods] == list(ALL_METHODS)
        assert {m.name: round(m.fit, 6) for m in rec.methods} == vision["methods"]
        assert rec.fit_label == ("own fit" if pose == 1 else "fit vs reference")
        assert (rec.reference_px is None) == (pose == 1)
        assert all(len(m.selected_px) > 100 for m in rec.methods)
        png = cv2.imread(str(folder / f"{name}.png"))
        assert png.shape[0] < 900 and png.shape[1] < PANEL_WIDTH + 800
        for m in rec.methods:  # every method's legend swatch and its lane on the image
            assert _mask(png[:, 8:21], method_colour(m.name), 5).all(axis=1).sum() >= 10, name
            assert _mask(png[:, PANEL_WIDTH:], method_colour(m.name), 12).sum() > 200, name
        if pose > 1:
            assert _mask(png[:, PANEL_WIDTH:], REFERENCE, 60).sum() > 100


def test_flat_backlight_and_shadow_keep_the_edge_and_shrink_the_png() -> None:
    """The noise of the backlight and of the tip's shadow is flattened to their levels; the
    pixels within GUARD_PX of the edge keep their camera values; the PNG gets much smaller."""
    import cv2

    from pivotd.daemon.reports import GUARD_PX, flatten_plateaus

    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:240, 0:320]
    r = np.hypot(xx - 160.0, yy - 120.0)
    clean = np.where(r < 80, 25.0, 130.0)
    ramp = np.clip((r - 78.0) / 4.0, 0.0, 1.0)  # a 4 px blurred edge from 78 to 82 px
    clean = 25.0 + (130.0 - 25.0) * ramp
    grey = np.clip(clean + rng.normal(0.0, 1.0, clean.shape), 0, 255).round().astype(np.uint8)
    flat = flatten_plateaus(grey)
    far_back = r > 82 + GUARD_PX + 4
    far_tip = r < 78 - GUARD_PX - 4
    assert np.unique(flat[far_back]).tolist() == [130]
    assert np.unique(flat[far_tip]).tolist() == [25]
    edge = (r > 78 - 0.5) & (r < 82 + 0.5)
    assert np.array_equal(flat[edge], grey[edge])  # the edge: untouched
    changed = flat != grey
    assert np.all(np.abs(flat[changed].astype(int) - grey[changed]) <= 4)  # within the noise
    size = [len(cv2.imencode(".png", g, [cv2.IMWRITE_PNG_COMPRESSION, 6])[1])
            for g in (grey, flat)]
    assert size[1] < size[0] / 4
