"""`pivotd camera grab` on folder cameras and on the pylon emulator."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from camera_support import feeder_for, rendered_frame

from pivotd.cli import main


def write_config(tmp_path: Path, cameras: dict) -> Path:
    # The robot is not built by `camera grab`; a non-sim driver avoids needing a scene.
    path = tmp_path / "pivotd.yaml"
    path.write_text(yaml.safe_dump({"robot": {"driver": "modbus-tcp"}, "cameras": cameras,
                                    "tools": {1: {"name": "stylus"}}}))
    return path


def folder_cameras(tmp_path: Path) -> Path:
    feeder = feeder_for(tmp_path)  # frames/x/frame.bmp = frame 0, frames/y/frame.bmp = frame 1
    return write_config(tmp_path, {
        "x": {"driver": "folder", "folder": "frames/x", "settle_s": 0.0},  # relative to config
        "y": {"driver": "folder", "folder": str(feeder.folders["y"]), "settle_s": 0.0},
    })


def read(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_grab_one_camera(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    config = folder_cameras(tmp_path)
    out = tmp_path / "shot.png"
    assert main(["camera", "grab", "--config", str(config), "--camera", "y", "--out",
                 str(out)]) == 0
    np.testing.assert_array_equal(read(out), rendered_frame(1))
    line = capsys.readouterr().out.strip()
    assert line.startswith("camera y (folder): 320x240 px, exposure 0 us, grey min ")
    assert line.endswith(f"-> {out}")


def test_grab_all_into_stem_names_and_into_a_directory(tmp_path: Path) -> None:
    config = folder_cameras(tmp_path)
    assert main(["camera", "grab", "--config", str(config), "--all", "--out",
                 str(tmp_path / "cell.png")]) == 0
    np.testing.assert_array_equal(read(tmp_path / "cell-x.png"), rendered_frame(0))
    np.testing.assert_array_equal(read(tmp_path / "cell-y.png"), rendered_frame(1))
    shots = tmp_path / "shots"
    shots.mkdir()
    assert main(["camera", "grab", "--config", str(config), "--all", "--out", str(shots)]) == 0
    assert sorted(p.name for p in shots.iterdir()) == ["x.png", "y.png"]
    # a directory named with a trailing slash is created
    new = tmp_path / "new" / "shots"
    assert main(["camera", "grab", "--config", str(config), "--all", "--out", f"{new}/"]) == 0
    assert sorted(p.name for p in new.iterdir()) == ["x.png", "y.png"]


def test_grab_on_the_basler_emulator(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("PYLON_CAMEMU", "2")
    feeder = feeder_for(tmp_path)
    roi = {"width": 320, "height": 240}
    config = write_config(tmp_path, {
        name: {"driver": "basler", "serial_number": serial, "roi": roi,
               "emulator_image_folder": str(feeder.folders[name])}
        for name, serial in (("x", "0815-0000"), ("y", "0815-0001"))
    })
    assert main(["camera", "grab", "--config", str(config), "--all", "--out",
                 str(tmp_path / "emu.png"), "--timeout", "2"]) == 0
    np.testing.assert_array_equal(read(tmp_path / "emu-x.png"), rendered_frame(0))
    np.testing.assert_array_equal(read(tmp_path / "emu-y.png"), rendered_frame(1))
    assert "camera x (basler): 320x240 px, exposure 10000 us" in capsys.readouterr().out


def test_a_failing_camera_prints_one_line_and_exits_2(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    feeder = feeder_for(tmp_path)
    config = write_config(tmp_path, {
        "x": {"driver": "folder", "folder": str(feeder.folders["x"]), "settle_s": 0.0},
        "y": {"driver": "folder", "folder": "empty"},
    })
    assert main(["camera", "grab", "--config", str(config), "--all", "--out",
                 str(tmp_path / "f.png"), "--timeout", "0.2"]) == 2
    captured = capsys.readouterr()
    assert (tmp_path / "f-x.png").is_file() and not (tmp_path / "f-y.png").exists()
    assert captured.err.strip().splitlines() == [
        f"pivotd camera: camera 'y': no complete image in {tmp_path / 'empty'} "
        "within 0.2 s"
    ]


def test_an_error_without_the_camera_name_gets_it(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "junk.png").write_bytes(b"no image")
    config = write_config(tmp_path, {"x": {"driver": "folder", "files": ["junk.png"]},
                                     "y": {"driver": "folder", "folder": "."}})
    assert main(["camera", "grab", "--config", str(config), "--camera", "x", "--out",
                 str(tmp_path / "a.png")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"pivotd camera: camera x: {tmp_path / 'junk.png'}: not a readable image")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--camera", "z", "--out", "a.png"], "--camera z: no such camera (known: x, y)"),
        (["--camera", "x", "--out", "/nonexistent/dir/a.png"], "directory /nonexistent/dir"),
        (["--camera", "x", "--out", "a.png", "--timeout", "0"], "--timeout 0: expected"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture,
                                           extra: list[str], message: str) -> None:
    config = folder_cameras(tmp_path)
    assert main(["camera", "grab", "--config", str(config), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_config_error_in_camera_settings_names_the_key(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    config = write_config(tmp_path, {"x": {"driver": "folder", "folder": ".", "fps": 3},
                                     "y": {"driver": "folder", "folder": "."}})
    assert main(["camera", "grab", "--config", str(config), "--camera", "x", "--out",
                 str(tmp_path / "a.png")]) == 2
    assert "cameras.x.fps: unknown key" in capsys.readouterr().err
