"""`pivotd camera grab`: grab one frame from a configured camera and save it as PNG.

    pivotd camera grab --config F --camera x --out frame.png
    pivotd camera grab --config F --all --out frame.png     # frame-x.png, frame-y.png
    pivotd camera grab --config F --all --out shots/        # shots/x.png, shots/y.png

Commissioning aid: opens only the cameras asked for (with the drivers and settings of the
daemon config), grabs one frame each, writes it losslessly and prints one line per camera
(size, exposure, grey levels, file), or one error line per camera that failed (exit 2).

``--all`` output naming: if ``--out`` is an existing directory or ends with ``/``, each frame is
``<dir>/<camera>.png``; otherwise ``--out`` is a file name and each camera's name is appended
to its stem (``frame.png`` -> ``frame-x.png``, ``frame-y.png``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = "check the cameras: grab a frame from one (or every) configured camera into a PNG"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="camera_command", metavar="ACTION", required=True)
    grab = sub.add_parser("grab", help="grab one frame and write it as PNG",
                          description="Grab one frame per camera and write it as PNG.")
    grab.add_argument("--config", metavar="FILE", default=None,
                      help="daemon config file (default: the embedded config/pivotd.yaml)")
    grab.add_argument("--set", dest="overrides", action="append", default=[],
                      metavar="KEY.PATH=VALUE", help="override a config key (value parsed as YAML)")
    which = grab.add_mutually_exclusive_group(required=True)
    which.add_argument("--camera", metavar="NAME", help="the camera to grab from (x or y)")
    which.add_argument("--all", action="store_true", help="grab from every configured camera")
    grab.add_argument("--out", metavar="PATH", required=True,
                      help="PNG file; with --all a directory (DIR/) or a file stem (F-x.png)")
    grab.add_argument("--timeout", metavar="SECONDS", type=float, default=None,
                      help="grab timeout in s (default: the driver's grab_timeout_s)")


def output_paths(out: str, cameras: list[str], all_cameras: bool) -> dict[str, Path]:
    """Where each camera's frame is written (see the module docstring)."""
    path = Path(out)
    if not all_cameras:
        return {cameras[0]: path}
    if out.endswith(("/", "\\")) or path.is_dir():
        return {name: path / f"{name}.png" for name in cameras}
    suffix = path.suffix or ".png"
    return {name: path.with_name(f"{path.stem}-{name}{suffix}") for name in cameras}


def run(args: argparse.Namespace) -> int:
    import asyncio

    from pivotd.config import CAMERA_NAMES, default_config_path, load_config
    from pivotd.errors import CliError

    config = load_config(args.config or default_config_path(), args.overrides)
    if args.all:
        names = list(CAMERA_NAMES)
    else:
        if args.camera not in config.cameras:
            known = ", ".join(config.cameras)
            raise CliError(f"--camera {args.camera}: no such camera (known: {known})")
        names = [args.camera]
    if args.timeout is not None and not 0 < args.timeout <= 600:
        raise CliError(f"--timeout {args.timeout:g}: expected 0 < S <= 600")
    targets = output_paths(args.out, names, args.all)
    if args.all and args.out.endswith(("/", "\\")):
        # an explicit directory is created; a plain file name still needs an existing parent
        Path(args.out).mkdir(parents=True, exist_ok=True)
    for path in targets.values():
        if not path.parent.is_dir():
            raise CliError(f"{path}: directory {path.parent} does not exist")
    return asyncio.run(_grab_all(config, names, targets, args.timeout))


async def _grab_all(config: Any, names: list[str], targets: dict[str, Path],
                    timeout_s: float | None) -> int:
    from pivotd.devices import open_cameras, open_sim_cell

    uses_sim = any(config.cameras[n].get("driver") == "sim" for n in names)
    sim_cell = open_sim_cell(config) if uses_sim else None
    cameras = open_cameras(config, sim_cell)
    failures = 0
    try:
        for name in names:
            try:
                print(await _grab_one(name, config.cameras[name]["driver"], cameras[name],
                                      targets[name], timeout_s))
            except Exception as exc:
                from pivotd.errors import PivotdError

                if not isinstance(exc, PivotdError):
                    raise
                text = str(exc)
                # Most driver messages already name the camera; add it where they do not
                # (a folder camera's BadFrame names the file).
                named = f"camera {name!r}" in text or f"cameras.{name}" in text
                print(f"pivotd camera: {text if named else f'camera {name}: {text}'}",
                      file=sys.stderr)
                failures += 1
    finally:
        if sim_cell is not None:
            await sim_cell.stop()
    return 2 if failures else 0


async def _grab_one(name: str, driver: str, camera: Any, path: Path,
                    timeout_s: float | None) -> str:
    import cv2
    import numpy as np

    from pivotd.errors import CliError

    await camera.open()
    try:
        frame = await (camera.grab() if timeout_s is None else camera.grab(timeout_s))
    finally:
        await camera.close()
    image = np.asarray(frame.image)
    if not cv2.imwrite(str(path), image):
        raise CliError(f"{path}: cannot write the PNG")
    height, width = image.shape[:2]
    return (
        f"camera {name} ({driver}): {width}x{height} px, exposure {frame.exposure_us:g} us, "
        f"grey min {int(image.min())} mean {float(image.mean()):.1f} max {int(image.max())} "
        f"-> {path}"
    )

