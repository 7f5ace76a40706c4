"""`pivotd difference --ref-x F --ref-y F --x-image F --y-image F --azimuth DEG --tilt DEG`.

Prints, per view, the translation reference - current (px) of the winning method in the mode
(bottom or centre), its normalised fit value, every method's result by bottom and by centre
(thesis Program 5), and the view that gives the z shift (``z_view``, ``z_shift_px``).
"""

from __future__ import annotations

import argparse
import json

from pivotd.commands.locate import (
    add_angle_arguments,
    add_vision_options,
    check_angles,
    check_same_size,
    read_image,
    vision_config,
    with_file,
)
from pivotd.errors import PivotdError

HELP = "pivot-point shift (px) between a reference and a current x/y image pair"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ref-x", required=True, metavar="FILE", help="reference x camera image")
    parser.add_argument("--ref-y", required=True, metavar="FILE", help="reference y camera image")
    parser.add_argument("--x-image", required=True, metavar="FILE", help="current x camera image")
    parser.add_argument("--y-image", required=True, metavar="FILE", help="current y camera image")
    add_angle_arguments(parser)
    add_angle_arguments(parser, prefix="ref-", required=False, what="reference")
    parser.add_argument("--mode", choices=("bottom", "centre"), default="bottom",
                        help="translate by the circles' bottoms (default) or centres")
    add_vision_options(parser)


def run(args: argparse.Namespace) -> int:
    from pivotd.vision import locate, make_reference
    from pivotd.vision.difference import pair_difference, view_difference

    cfg = vision_config(args)
    check_angles("", args.azimuth, args.tilt, cfg.max_tilt_deg, cfg.min_tilt_deg)
    check_angles("ref-", args.ref_azimuth, args.ref_tilt, cfg.max_tilt_deg,
                 cfg.min_tilt_deg)
    paths = [args.ref_x, args.ref_y, args.x_image, args.y_image]
    images = [read_image(p) for p in paths]
    check_same_size(paths, images)
    out = {}
    for i, view in enumerate(("x", "y")):
        ref_path, cur_path = paths[i], paths[i + 2]
        try:
            ref = make_reference(images[i], view, args.ref_azimuth, args.ref_tilt, cfg)
        except PivotdError as exc:
            raise with_file(ref_path, exc) from None
        try:
            cur = locate(images[i + 2], view, args.azimuth, args.tilt, cfg)
            out[view] = view_difference(ref, cur, args.mode, cfg)
        except PivotdError as exc:
            raise with_file(cur_path, exc) from None
    pair = pair_difference(out["x"], out["y"])
    if args.json:
        print(json.dumps(pair.as_dict(), allow_nan=False))
        return 0
    print(f"{'view':<5}{'method':<11}{'shift x':>11}{'shift y':>11}{'fit':>8}"
          f"   (px, reference - current, by {args.mode})")
    for view, d in out.items():
        print(f"{view:<5}{d.method:<11}{d.shift_px[0]:11.3f}{d.shift_px[1]:11.3f}{d.fit:8.3f}")
    print(f"z (image x) from the {pair.z_view} view: {pair.z_shift_px:.3f} px")
    return 0
