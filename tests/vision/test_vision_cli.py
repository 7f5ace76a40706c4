"""`pivotd locate` and `pivotd difference`: JSON and table output, bad inputs (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pivotd.cli import main
from pivotd.drivers.sim.render import (
    CameraModel,
    ImagingConditions,
    ToolShape,
    render_pair,
    render_view,
    tool_axis,
)
from pivotd.vision import methods


def strict_json(text: str):
    """json.loads that refuses NaN / Infinity (not JSON)."""
    def refuse(name: str):
        raise ValueError(f"non-JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("vision_cli")
    cond = ImagingConditions(second_object=True)
    out: dict = {}
    poses = [("ref", (0, 0, 0), 0.0, 0.0), ("cur", (0.01, -0.02, 0.03), 45.0, 30.0)]
    for name, pos, az, tilt in poses:
        pair = render_pair(ToolShape(), pos, az, tilt, cond, rng=np.random.default_rng(5))
        for view, rv in zip(("x", "y"), pair, strict=True):
            path = d / f"{name}_{view}.png"
            cv2.imwrite(str(path), rv.image)
            out[f"{name}_{view}"] = str(path)
            out[f"{name}_{view}_truth"] = rv.truth
    out["dir"] = d
    return out


def test_locate_json(images, capsys) -> None:
    rc = main(["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--json"])
    assert rc == 0
    doc = strict_json(capsys.readouterr().out)
    for view in ("x", "y"):
        v = doc[view]
        truth = images[f"cur_{view}_truth"]
        assert np.hypot(*np.subtract(v["centre_px"], truth.centre_px)) < 0.05
        assert np.hypot(*np.subtract(v["bottom_px"], truth.bottom_px)) < 0.08
        assert v["radius_px"] == pytest.approx(truth.radius_px, abs=0.1)
        assert v["method"] in v["methods"] and len(v["methods"]) == 6
        assert set(v["methods"]["raw"]) >= {"centre_px", "bottom_px", "radius_px", "score"}


def test_locate_table_and_pixel_edges(images, capsys) -> None:
    rc = main(["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--edges", "pixel", "--methods", "raw,ransac"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("view") and len(lines) == 3
    assert lines[1].split()[0] == "x" and lines[1].split()[1] in ("raw", "ransac")


def test_difference_json(images, capsys) -> None:
    rc = main(["difference", "--ref-x", images["ref_x"], "--ref-y", images["ref_y"],
               "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--ref-azimuth", "0", "--ref-tilt", "0",
               "--json"])
    assert rc == 0
    doc = strict_json(capsys.readouterr().out)
    for view in ("x", "y"):
        truth = np.subtract(images[f"ref_{view}_truth"].bottom_px,
                            images[f"cur_{view}_truth"].bottom_px)
        truth_c = np.subtract(images[f"ref_{view}_truth"].centre_px,
                              images[f"cur_{view}_truth"].centre_px)
        assert np.hypot(*np.subtract(doc[view]["shift_px"], truth)) < 0.1
        assert doc[view]["method"] in doc[view]["methods"]
        assert -1.0 <= doc[view]["fit"] <= 1.0
        won = doc[view]["methods"][doc[view]["method"]]
        assert won["shift_bottom_px"] == doc[view]["shift_px"] and won["fit_bottom"] > 0.5
        assert np.hypot(*np.subtract(won["shift_centre_px"], truth_c)) < 0.1
        assert won["fit_centre"] > 0.5
    assert doc["mode"] == "bottom" and doc["z_view"] in ("x", "y")
    assert doc["z_shift_px"] == pytest.approx(doc[doc["z_view"]]["shift_px"][0])
    z_truth = (images[f"ref_{doc['z_view']}_truth"].bottom_px[0]
               - images[f"cur_{doc['z_view']}_truth"].bottom_px[0])
    assert doc["z_shift_px"] == pytest.approx(z_truth, abs=0.1)
    rc = main(["difference", "--ref-x", images["ref_x"], "--ref-y", images["ref_y"],
               "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--mode", "centre"])
    assert rc == 0 and "by centre" in capsys.readouterr().out


def test_json_is_strict_when_a_method_fails(images, capsys, monkeypatch) -> None:
    """A failed method (here curvature selects no point) has rms_px NaN inside: null in JSON."""
    monkeypatch.setitem(methods.REGISTRY, "curvature",
                        lambda tip, cfg: np.zeros(len(tip.points), dtype=bool))
    rc = main(["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--json"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "NaN" not in out
    doc = strict_json(out)
    for view in ("x", "y"):
        failed = doc[view]["methods"]["curvature"]
        assert failed["rms_px"] is None and failed["centre_px"] is None
        assert failed["score"] == -1.0 and "at least 4 needed" in failed["error"]
        assert doc[view]["method"] != "curvature" and doc[view]["radius_px"] == pytest.approx(
            images[f"cur_{view}_truth"].radius_px, abs=0.1)
    rc = main(["difference", "--ref-x", images["ref_x"], "--ref-y", images["ref_y"],
               "--x-image", images["cur_x"], "--y-image", images["cur_y"],
               "--azimuth", "45", "--tilt", "30", "--json"])
    assert rc == 0
    doc = strict_json(capsys.readouterr().out)
    failed = doc["x"]["methods"]["curvature"]
    assert failed["shift_px"] is None and failed["shift_centre_px"] is None
    assert failed["fit"] == -1.0 and "at least 4 needed" in failed["error"]


def bad_cases(images) -> list[tuple[list[str], str]]:
    d: Path = images["dir"]
    blank = d / "blank.png"
    cv2.imwrite(str(blank), np.full((2048, 2448), 225, np.uint8))
    small = d / "small.png"
    cv2.imwrite(str(small), np.full((100, 120), 225, np.uint8))
    junk = d / "junk.png"
    junk.write_bytes(b"not a png at all")
    # the tool entering from the left (mirrored), with the default entry side "right": the
    # dark block then touches the right border (was located at its corner, r 65 px)
    mirrored = d / "mirrored.png"
    mirrored_plain = d / "mirrored_plain.png"
    for path, second in ((mirrored, True), (mirrored_plain, False)):
        rv = render_view(ToolShape(), (0.01, 0, 0), tool_axis(0, 20), CameraModel("x"),
                         ImagingConditions(second_object=second), rng=np.random.default_rng(8))
        cv2.imwrite(str(path), np.ascontiguousarray(rv.image[:, ::-1]))
    base = ["--azimuth", "45", "--tilt", "30"]
    return [
        (["locate", "--x-image", str(mirrored), "--y-image", images["cur_y"],
          "--azimuth", "0", "--tilt", "20"], "mirrored.png: no plausible tip circle in view x"),
        (["locate", "--x-image", str(mirrored_plain), "--y-image", images["cur_y"],
          "--azimuth", "0", "--tilt", "20"],
         "mirrored_plain.png: no tool entering from the right"),
        (["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"],
          "--azimuth", "45", "--tilt", "-1.5"], "--tilt -1.5: out of range -1..50 deg"),
        (["locate", "--x-image", str(d / "missing.png"), "--y-image", images["cur_y"], *base],
         "missing.png: no such file"),
        (["locate", "--x-image", str(junk), "--y-image", images["cur_y"], *base],
         "junk.png: unreadable"),
        (["locate", "--x-image", str(blank), "--y-image", images["cur_y"], *base],
         "blank.png: no tool found"),
        (["locate", "--x-image", images["cur_x"], "--y-image", str(small), *base],
         "small.png: image size"),
        (["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"],
          "--azimuth", "45", "--tilt", "70"], "--tilt 70: out of range"),
        (["difference", "--ref-x", images["ref_x"], "--ref-y", str(blank),
          "--x-image", images["cur_x"], "--y-image", images["cur_y"], *base],
         "blank.png: no tool found"),
        (["locate", "--x-image", images["cur_x"], "--y-image", images["cur_y"], *base,
          "--methods", "magic"], "unknown data-selection method"),
    ]


def test_bad_inputs_exit_2_with_one_line(images, capsys) -> None:
    for argv, expected in bad_cases(images):
        rc = main(argv)
        err = capsys.readouterr().err.strip()
        assert rc == 2, argv
        assert len(err.splitlines()) == 1 and expected in err, (argv, err)
        assert "Traceback" not in err
