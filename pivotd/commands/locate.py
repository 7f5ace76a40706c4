"""`pivotd locate --x-image F --y-image F --azimuth DEG --tilt DEG [--json]`.

Locates the tip circle in both views and prints, per view, the centre, bottom and radius (px)
of the winning data-selection method and every method's result.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from typing import TYPE_CHECKING

from pivotd.errors import CliError, PivotdError

if TYPE_CHECKING:
    import numpy as np

HELP = "locate the pivot point (tip circle) in an x/y camera image pair"


# --- helpers shared with `pivotd difference` ----------------------------------------------
def read_image(path: str) -> np.ndarray:
    """Read an image file as stored (grey or colour); CliError naming the file otherwise."""
    import cv2

    if not os.path.exists(path):
        raise CliError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise CliError(f"{path}: not a regular file")
    try:
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # pragma: no cover - OpenCV raises only on exotic input
        raise CliError(f"{path}: unreadable image ({exc.msg})") from None
    if image is None:
        raise CliError(f"{path}: unreadable or not an image")
    return image


def with_file(path: str, exc: PivotdError) -> PivotdError:
    """The same error class and code with the file name in front of the message."""
    return type(exc)(f"{path}: {exc}", exc.code)


def add_angle_arguments(parser: argparse.ArgumentParser, prefix: str = "",
                        required: bool = True, what: str = "tool") -> None:
    opt = f"--{prefix}azimuth"
    parser.add_argument(opt, type=float, required=required, default=0.0, metavar="DEG",
                        help=f"{what} azimuth (deg, rotation about robot z)")
    parser.add_argument(f"--{prefix}tilt", type=float, required=required, default=0.0,
                        metavar="DEG", help=f"{what} tilt (deg, angle from robot z)")


def add_vision_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--edges", choices=("subpixel", "pixel"), default="subpixel",
                        help="edge points: sub-pixel iso-contour or the thesis's pixel contour")
    parser.add_argument("--methods", default=None, metavar="LIST",
                        help="comma-separated data-selection methods (default: all six)")


def check_angles(name: str, azimuth: float, tilt: float, max_tilt: float,
                 min_tilt: float = -1.0) -> None:
    if not math.isfinite(azimuth) or not -360.0 <= azimuth <= 360.0:
        raise CliError(f"--{name}azimuth {azimuth:g}: out of range -360..360 deg")
    if not math.isfinite(tilt) or not min_tilt <= tilt <= max_tilt:
        raise CliError(f"--{name}tilt {tilt:g}: out of range {min_tilt:g}..{max_tilt:g} deg")


def vision_config(args: argparse.Namespace):
    from pivotd.vision import ALL_METHODS, VisionConfig

    methods = ALL_METHODS
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    try:
        return VisionConfig(edges=args.edges, methods=methods)
    except ValueError as exc:
        raise CliError(f"--methods: {exc}") from None


def check_same_size(paths: list[str], images: list[np.ndarray]) -> None:
    first = images[0].shape[:2]
    for path, image in zip(paths[1:], images[1:], strict=True):
        if image.shape[:2] != first:
            raise CliError(f"{path}: image size {image.shape[1]}x{image.shape[0]} differs from "
                           f"{paths[0]} ({first[1]}x{first[0]})")



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--x-image", required=True, metavar="FILE", help="x camera image file")
    parser.add_argument("--y-image", required=True, metavar="FILE", help="y camera image file")
    add_angle_arguments(parser)
    add_vision_options(parser)


def run(args: argparse.Namespace) -> int:
    from pivotd.vision import locate

    cfg = vision_config(args)
    check_angles("", args.azimuth, args.tilt, cfg.max_tilt_deg, cfg.min_tilt_deg)
    paths = [args.x_image, args.y_image]
    images = [read_image(p) for p in paths]
    check_same_size(paths, images)
    out = {}
    for view, path, image in zip(("x", "y"), paths, images, strict=True):
        try:
            out[view] = locate(image, view, args.azimuth, args.tilt, cfg)
        except PivotdError as exc:
            raise with_file(path, exc) from None
    if args.json:
        print(json.dumps({v: m.as_dict() for v, m in out.items()}, allow_nan=False))
        return 0
    print(f"{'view':<5}{'method':<11}{'centre x':>11}{'centre y':>11}{'bottom x':>11}"
          f"{'bottom y':>11}{'radius':>9}   (px)")
    for view, m in out.items():
        print(f"{view:<5}{m.method:<11}{m.centre_px[0]:11.3f}{m.centre_px[1]:11.3f}"
              f"{m.bottom_px[0]:11.3f}{m.bottom_px[1]:11.3f}{m.radius_px:9.3f}")
    return 0
