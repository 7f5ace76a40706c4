"""Scene file: defaults, the shipped scenes, and validation errors with exact key paths."""

from __future__ import annotations

from pathlib import Path

import pytest

from pivotd.drivers.sim.scene import (
    CameraFault,
    Scene,
    load_scene,
    scene_from_mapping,
)
from pivotd.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SCENES = sorted((ROOT / "config" / "scenes").glob("*.yaml"))
NOMINAL_TCP = (0.0, 0.0, -120.0)  # tool 1 of config/pivotd.yaml


def error_of(data: object) -> str:
    with pytest.raises(ConfigError) as info:
        scene_from_mapping(data)
    return str(info.value)


def test_every_shipped_scene_loads() -> None:
    names = {p.name for p in SCENES}
    assert "default.yaml" in names
    assert len(SCENES) >= 5
    for path in SCENES:
        scene = load_scene(path)
        assert isinstance(scene, Scene), path


def test_default_scene_is_realistic() -> None:
    scene = load_scene(ROOT / "config" / "scenes" / "default.yaml")
    tcp = scene.tool.true_tcp_mm
    across = (tcp[0] ** 2 + tcp[1] ** 2) ** 0.5
    along = abs(tcp[2] - NOMINAL_TCP[2])
    assert 0.0 < across <= 0.5 and 0.0 < along <= 1.0
    assert scene.tool.tip_radius_mm == 0.5
    assert scene.reference_mm == (0.0, 0.0, 0.0)
    assert scene.robot.repeatability_mm == 0.001
    assert scene.robot.command_resolution_mm == 0.001
    assert scene.robot.geometry.is_ideal
    for view in ("x", "y"):
        model = scene.camera_model(view)
        assert model.view == view and (model.width_px, model.height_px) == (2448, 2048)
        assert abs(model.ppmm - 359.774) / 359.774 < 0.005
        assert 0 < max(abs(a) for a in model.misalignment_deg) <= 1.0
    # per-camera imaging overrides the common section key by key
    assert scene.cameras.y.imaging.vignetting == 0.08
    assert scene.cameras.x.imaging.vignetting == 0.06
    assert scene.cameras.y.imaging.blur_sigma_px == scene.cameras.imaging.blur_sigma_px
    # the two cameras carry different fixed dust
    assert scene.imaging_conditions("x").dust_seed != scene.imaging_conditions("y").dust_seed
    assert scene.camera_faults == ()


def test_test_scenes_cover_four_tool_shapes_offsets_and_faults() -> None:
    scenes = [load_scene(p) for p in SCENES]
    bodies = {s.tool.body for s in scenes} | {t.body for s in scenes for t in s.tools.values()}
    assert bodies >= {"stylus", "cone", "cylinder", "needle"}
    assert any(not s.robot.geometry.is_ideal for s in scenes)
    assert any(s.camera_faults for s in scenes)
    assert any(s.robot.faults.stall_move or s.robot.faults.fault_during_move for s in scenes)
    for s in scenes:  # every test scene's true TCP stays within the envelope
        x, y, z = s.tool.true_tcp_mm
        assert (x * x + y * y) ** 0.5 <= 0.5 + 1e-9 and abs(z + 120.0) <= 1.0 + 1e-9


def test_empty_scene_is_the_defaults() -> None:
    scene = scene_from_mapping(None)
    assert scene == Scene()
    assert scene.tool.true_tcp_mm == NOMINAL_TCP
    assert scene.seed == 1 and scene.time_scale == 1.0


@pytest.mark.parametrize(("data", "message"), [
    ({"tool": {"colour": "red"}},
     "tool.colour: unknown key (known here: asymmetry, asymmetry_angle_deg, "
     "ball_offset_azimuth_deg, ball_offset_mm, body, "),
    ({"cameras": {"z": {}}}, "cameras.z: unknown key (known here: imaging, x, y)"),
    ({"robot": {"faults": {"explode": 1}}}, "robot.faults.explode: unknown key"),
    ({"tool": {"tip_radius_mm": 9.0}}, "tool.tip_radius_mm: 9.0 mm is above the maximum 5.0 mm"),
    ({"tool": {"true_tcp_mm": [0, 0, -900]}},
     "tool.true_tcp_mm[2]: -900.0 mm is below the minimum -500.0 mm"),
    ({"time_scale": 0}, "time_scale: 0.0 is below the minimum 0.01"),
    ({"robot": {"repeatability_mm": 20}},
     "robot.repeatability_mm: 20.0 mm is above the maximum 10.0 mm"),
    ({"robot": {"geometry": {"tilt_zero_deg": 2.5}}},
     "robot.geometry.tilt_zero_deg: 2.5 deg is above the maximum 1.0 deg"),
    ({"robot": {"geometry": {"after_tilt": {"translation_mm": [0, 6, 0]}}}},
     "robot.geometry.after_tilt.translation_mm[1]: 6.0 mm is above the maximum 5.0 mm"),
    ({"robot": {"geometry": {"linear_axes": [[1, 0, 0], [0, 1.02, 0], [0, 0, 1]]}}},
     "robot.geometry.linear_axes[1][1]: 1.02 is 0.02 off the identity (at most 0.01)"),
    ({"cameras": {"y": {"imaging": {"vignetting": 2}}}},
     "cameras.y.imaging.vignetting: 2.0 is above the maximum 0.9"),
    ({"cameras": {"imaging": {"blur_sigma_px": "soft"}}},
     "cameras.imaging.blur_sigma_px: expected a number, got 'soft'"),
    ({"cameras": {"x": {"image_y_sign": 0}}}, "cameras.x.image_y_sign: 0 is not one of [1, -1]"),
    ({"seed": 1.5}, "seed: expected an integer, got 1.5"),
    ({"tool": {"true_tcp_mm": [0.1, 0.2]}}, "tool.true_tcp_mm: expected 3 values, got 2"),
    ({"tool": {"true_tcp_mm": "0 0 -120"}}, "tool.true_tcp_mm: expected a list, got '0 0 -120'"),
    ({"tool": {"body": "spoon"}},
     "tool.body: 'spoon' is not one of ['stylus', 'cone', 'cylinder', 'needle', 'pencil']"),
    ({"tool": {"wear_flat_mm": 0.6}}, "tool.wear_flat_mm: 0.6 must be below tip_radius_mm 0.5"),
    ({"cameras": {"imaging": {"tool_grey": 230}}},
     "cameras.imaging.tool_grey: 230.0 must be below background_grey 225.0 (a backlit "
     "silhouette)"),
    ({"camera_faults": [{"kind": "timeout"}, {"kind": "melt"}]},
     "camera_faults[1].kind: 'melt' is not one of ['timeout', 'slow', 'disconnect', 'blank', "
     "'saturated', 'half_exposed', 'out_of_view', 'second_object', 'second_tool', "
     "'dust_on_tip', 'repeat_previous', 'frozen']"),
    ({"camera_faults": [{"camera": "x"}]}, "camera_faults[0].kind: required key is missing"),
    ({"camera_faults": [{"kind": "blank", "from_grab": 0}]},
     "camera_faults[0].from_grab: 0 is below the minimum 1"),
    ({"camera_faults": {"kind": "blank"}}, "camera_faults: expected a list"),
    ({"mounted": "cone"}, "mounted: 'cone' is not in tools (known: none)"),
    ({"mounted": "a", "tools": {"a": {}}, "tool": {}},
     "mounted: give either tool (the mounted tool itself) or mounted (a name in tools), "
     "not both"),
    ({"tools": {"a": {"tip_radius_mm": -1}}},
     "tools.a.tip_radius_mm: -1.0 mm is below the minimum 0.05 mm"),
    ({"robot": {"limits": {"upper": {"tilt": 50}}}},
     "robot.limits.upper: give all five axes (x, y, z, azimuth, tilt); missing: x, y, z, "
     "azimuth"),
    ({"robot": {"home": {"tilt": 80}}},
     "robot.home: outside the limits: tilt 80.0000 deg is above the upper limit 61.0000 deg"),
    ([1, 2], "(top level): expected a mapping, got list"),
])
def test_validation_errors_name_the_key_path(data: object, message: str) -> None:
    assert error_of(data).startswith(message)


def test_load_scene_prefixes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("tool:\n  tip_radius_mm: 0.01\n")
    with pytest.raises(ConfigError) as info:
        load_scene(path)
    assert str(info.value) == f"{path}: tool.tip_radius_mm: 0.01 mm is below the minimum 0.05 mm"
    path.write_text("tool: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: line \d+: not valid YAML"):
        load_scene(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scene(tmp_path / "missing.yaml")


def test_mounted_tool_from_the_library() -> None:
    scene = scene_from_mapping({
        "tools": {"cone-2": {"body": "cone", "tool_id": 2, "true_tcp_mm": [0.1, 0, -119.5]},
                  "needle": {"body": "needle", "name": "needle 0.6"}},
        "mounted": "cone-2",
    })
    assert scene.tool.name == "cone-2" and scene.tool.body == "cone"
    assert scene.tool.true_tcp_mm == (0.1, 0.0, -119.5) and scene.tool.tool_id == 2
    assert scene.tools["needle"].name == "needle 0.6"
    assert scene.tool.shape().resolved_body_radius_mm() == 1.5


def test_robot_section_is_the_controller_settings_plus_geometry() -> None:
    scene = scene_from_mapping({"robot": {
        "settle_s": 0.05, "faults": {"stall_move": 3},
        "geometry": {"tilt_zero_deg": 0.05, "after_tilt": {"translation_mm": [0.1, 0, 0]}}}})
    settings = scene.robot.controller_settings()
    assert type(settings).__name__ == "ControllerSettings"
    assert settings.settle_s == 0.05 and settings.faults.stall_move == 3
    geometry = settings.geometry
    assert geometry.tilt_zero_deg == 0.05
    assert geometry.after_tilt.translation_mm == (0.1, 0.0, 0.0)
    assert not scene.robot.geometry.is_ideal


def test_camera_fault_schedule() -> None:
    always = CameraFault(kind="blank")
    nth = CameraFault(kind="blank", camera="x", from_grab=3, grabs=1)
    first_two = CameraFault(kind="blank", camera="y", grabs=2)
    assert [always.applies("x", n) for n in (1, 2, 50)] == [True, True, True]
    assert [nth.applies("x", n) for n in (1, 2, 3, 4)] == [False, False, True, False]
    assert not nth.applies("y", 3)
    assert [first_two.applies("y", n) for n in (1, 2, 3)] == [True, True, False]


def test_every_field_has_a_doc_and_docs_mention_it() -> None:
    import dataclasses
    import typing

    doc = (ROOT / "docs" / "scene.md").read_text()

    def walk(cls: type, prefix: str) -> typing.Iterator[tuple[str, dataclasses.Field]]:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            yield prefix + f.name, f
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp) and isinstance(tp, type):
                yield from walk(tp, prefix + f.name + ".")

    import re

    quoted = " ".join(re.findall(r"`([^`]*)`", doc))

    def documented(key: str) -> bool:
        return re.search(rf"\b{re.escape(key.split('.')[-1])}\b", quoted) is not None

    missing = [key for key, f in walk(Scene, "") if not documented(key)]
    assert not missing, f"docs/scene.md does not document {missing}"
    undocumented = [key for key, f in walk(Scene, "") if not f.metadata.get("doc")
                    and not key.startswith(("robot.limits", "robot.home"))]
    assert not undocumented
