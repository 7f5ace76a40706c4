"""`pivotd solve-tcp FILE`: solve the TCP from recorded flange poses.

FILE: 4x4 matrices as text (4 rows per pose) or CSV with the header tx,ty,tz,qx,qy,qz,qw
(or x,y,z,azimuth,tilt), optionally with residual_x,residual_y,residual_z columns
(pivotd.calibration.posefile). Prints a short report, or with --json one JSON object
(TcpSolution.to_json_dict). A degenerate set or an unreadable file exits 2 with one line.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pivotd.calibration.tcp import TcpSolution

HELP = "solve the tool centre point (TCP) from recorded flange poses"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="pose file (4x4 matrices text, or CSV)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--method", choices=("stacked", "pairwise"), default="stacked",
                        help="stacked [R_i -I][t;p] = -t_i (default) or pairwise (thesis Eq. 93)")
    parser.add_argument("--reject", choices=("none", "sigma", "ransac"), default="none",
                        help="outlier rejection: none (default), iterative 3-sigma, or RANSAC")
    parser.add_argument("--singular-value-threshold", type=float, default=0.01, metavar="SECONDS",
                        help="singular values below S count as zero (default 0.01)")
    parser.add_argument("--min-rotation-spread", type=float, default=15.0, metavar="DEG",
                        help="refuse sets with a smaller rotation spread (default 15 deg)")
    parser.add_argument("--ransac-threshold", type=float, default=4.0, metavar="MM",
                        help="RANSAC inlier distance (default 4 mm)")


def format_report(s: TcpSolution, source: str) -> str:
    """Human-readable summary of a TcpSolution (mm, um, deg)."""

    def vec(v: object) -> str:
        return "(" + ", ".join(f"{float(x):.4f}" for x in v) + ")"  # type: ignore[attr-defined]

    rejected = ", ".join(str(i) for i in s.poses_rejected) or "none"
    return "\n".join([
        f"{source}: {s.poses_used} poses used, method {s.method}, rejection {s.reject}",
        f"tcp (flange -> pivot)   {vec(s.tcp_mm)} mm",
        f"pivot (base)            {vec(s.pivot_mm)} mm",
        f"tcp 1-sigma             {vec(s.tcp_sigma_um)} um",
        f"rms per coordinate      {s.rms_per_coordinate_mm:.4f} mm",
        f"rms 3-D                 {s.rms_3d_mm:.4f} mm",
        f"mean / max distance     {s.mean_distance_mm:.4f} / {s.max_distance_mm:.4f} mm",
        f"singular values         {', '.join(f'{v:.4g}' for v in s.singular_values)}",
        f"condition number        {s.condition_number:.4g}",
        f"rotation spread         {s.rotation_spread_deg:.3f} deg",
        f"poses rejected          {rejected}",
    ])


def run(args: argparse.Namespace) -> int:
    import json

    from pivotd.calibration.posefile import read_poses
    from pivotd.calibration.tcp import TcpOptions, solve_tcp
    from pivotd.errors import DegenerateFit

    pose_set = read_poses(args.file)
    options = TcpOptions(
        singular_value_threshold=args.singular_value_threshold,
        min_rotation_spread_deg=args.min_rotation_spread,
        ransac_threshold_mm=args.ransac_threshold,
    )
    try:
        solution = solve_tcp(pose_set.poses, pose_set.residuals_mm, method=args.method,
                             reject=args.reject, options=options)
    except DegenerateFit as exc:
        raise DegenerateFit(f"{args.file}: {exc}") from None
    if args.json:
        d = solution.to_json_dict()
        d["file"] = str(args.file)
        d["format"] = pose_set.format
        print(json.dumps(d))
    else:
        print(format_report(solution, str(args.file)))
    return 0
