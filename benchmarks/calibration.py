"""Calibration benchmark: pivotd's pivot job against the thesis' plain servo procedure.

    .venv/bin/python benchmarks/calibration.py [--scenes 12] [--seed 6] [--time-scale 200]
                                              [--asymmetry 0.001] [--asymmetry-min 0] [--json]
                                              [--shapes classic|tip-shapes]

Scenes: the default scene (config/scenes/default.yaml) with, per scene, one of 4 tool shapes
(stylus, cone, cylinder, needle; in turn) and a true TCP drawn off the nominal (0, 0, -120) mm
from the seed: 0.1-0.5 mm across the tool (any direction) and 0.2-1.0 mm along it (either
sign), a tip out of roundness drawn from ``--asymmetry-min``..``--asymmetry`` and a fresh
scene seed (image noise, dust, robot repeatability 1 um). Every move takes 0.3 s
(``time_per_move_s: 0.3``, settling included). The cell config is nominal only (PPMM
359.774 for both cameras, the reference point at the origin), as the daemon's.

``--shapes tip-shapes``: the shapes cycle through the tools of
config/scenes/tip-shapes.yaml instead (tangent cones of 3-30 deg, the pencil, a needle, a
cylinder, balls of 0.25 and 1.5 mm on thin stems, a wide body, a worn flat, an out-of-round
tip: each tool's own radius, body, angle, flat and out-of-roundness; the drawn out-of-roundness
only where the tool has none).

Procedures, both run on every scene in the same run (fresh cell each):
  * pivotd: residual correction (accept <= 30 um per axis and correct it in the solve), TCP
    estimate updated after every pose and re-solved from pose 4 (ProcedureConfig defaults);
  * thesis (baseline): servo every pose until every axis is within 10 um, no residual
    correction, no early re-estimate (ProcedureConfig.thesis_baseline()). Only the servo
    policy is the thesis'; the vision, the pose planner and the TCP solver are pivotd's.

  * pivotd without seeing while moving (``see_while_moving: false``): every pair measured
    before the next move, as the thesis does (the same run's comparison for the overlap).
  * pivotd with the tip windows set on the cameras (``tip_window.on_camera: true``): the
    cameras send the windows instead of whole frames (the default cuts them in memory).
  * recal: pivotd on the same scene again, its first result stored (``start_tcp``).

Figures: true TCP error (3-D, um) max and RMS over the scenes; image pairs per pose (the
reference pair included, K = 8); robot moves; the physical limit (moves x 0.3 s); the cycle
time for 8 poses = moves x 0.3 s + pairs x exposure (2 ms) + the time the job waits for the
image pipeline on this machine (the simulated cameras' rendering is excluded: a real camera
does not render): every pair's measurement, less what runs behind a move - a measurement
behind a move costs only what it takes longer than the moves made meanwhile (0.3 s each; the
simulated moves themselves take ~1.5 ms of wall time at ``--time-scale`` 200, so the job's
own wait is rescaled to the cell's move time); its ratio to the limit; computing (the
pipeline's run time) and waiting per calibration; the pixels the cameras delivered (every
grab, the tool check's looks included; Mono8: MB), their transfer time on two GigE links in
parallel (115 MB/s each; not in the cycle time above, which models a camera's exposure only)
and the cycle time with it (``cycle_gige_s``). Ratios pivotd / thesis. Exit status 1 when
a target is missed (error max <= 2 um, RMS <= 1 um, pairs per pose <= 1.5, cycle time
<= 2.7 s = 1.12 x the 8-move limit).
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pivotd.calibration.camera_transform import NominalCameraMapping  # noqa: E402
from pivotd.configtools import load_yaml  # noqa: E402
from pivotd.drivers.sim.camera import SimCamera  # noqa: E402
from pivotd.drivers.sim.robot_driver import SimRobot  # noqa: E402
from pivotd.drivers.sim.scene import DEFAULT_SCENE_PATH, scene_from_mapping  # noqa: E402
from pivotd.drivers.sim.world import SimCell  # noqa: E402
from pivotd.procedure.config import ProcedureConfig, TipWindowSettings  # noqa: E402
from pivotd.procedure.jobs import CellSetup, ToolSetup, baseline_config, make_job  # noqa: E402

NOMINAL_TCP_MM = (0.0, 0.0, -120.0)
NOMINAL_PPMM = 359.774
SHAPES = ("stylus", "cone", "cylinder", "needle")
MOVE_S = 0.3
EXPOSURE_S = 0.002
#: a GigE Vision link's payload rate (bytes/s): 1 Gbit/s less the protocol overheads
GIGE_BYTES_S = 115e6
TARGETS = {"error_max_um": 2.0, "error_rms_um": 1.0, "pairs_per_pose": 1.5, "cycle_s": 2.7}


TIP_SHAPE_KEYS = ("tip_radius_mm", "body", "body_radius_mm", "cone_half_angle_deg",
                  "wear_flat_mm", "asymmetry", "asymmetry_angle_deg")


def tip_shape_tools() -> dict[str, dict[str, Any]]:
    """The tools of config/scenes/tip-shapes.yaml, their shape keys only."""
    tools = load_yaml(Path(__file__).resolve().parents[1] / "config" / "scenes"
                      / "tip-shapes.yaml")["tools"]
    return {name: {k: v for k, v in tool.items() if k in TIP_SHAPE_KEYS}
            for name, tool in tools.items()}


@dataclass(frozen=True)
class SceneSpec:
    index: int
    shape: str
    true_tcp_mm: tuple[float, float, float]
    asymmetry: float
    seed: int
    tool_keys: tuple[tuple[str, Any], ...] = ()


def scene_specs(count: int, seed: int, max_asymmetry: float, min_asymmetry: float = 0.0,
                shapes: dict[str, dict[str, Any]] | None = None) -> list[SceneSpec]:
    """Seeded scenes: shapes in turn, TCP 0.1-0.5 mm across and 0.2-1.0 mm along."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        across = rng.uniform(0.1, 0.5)
        angle = rng.uniform(0.0, 2 * math.pi)
        along = rng.uniform(0.2, 1.0) * rng.choice([-1.0, 1.0])
        tcp = (float(across * math.cos(angle)), float(across * math.sin(angle)),
               float(NOMINAL_TCP_MM[2] - along))
        asym = float(rng.uniform(min_asymmetry, max_asymmetry))
        scene_seed = int(rng.integers(1, 2**31 - 1))
        if shapes is None:
            out.append(SceneSpec(i + 1, SHAPES[i % len(SHAPES)], tcp, asym, scene_seed))
        else:
            name = list(shapes)[i % len(shapes)]
            keys = dict(shapes[name])
            if not keys.get("asymmetry"):
                keys["asymmetry"] = asym
            out.append(SceneSpec(i + 1, name, tcp, float(keys["asymmetry"]), scene_seed,
                                 tuple(keys.items())))
    return out


def build_cell(spec: SceneSpec, time_scale: float) -> SimCell:
    data: dict[str, Any] = copy.deepcopy(load_yaml(DEFAULT_SCENE_PATH))
    data["seed"] = spec.seed
    data["time_scale"] = time_scale
    data["robot"].update({"time_per_move_s": MOVE_S, "settle_s": 0.0})
    if spec.tool_keys:
        data["tool"] = {"name": spec.shape, "true_tcp_mm": list(spec.true_tcp_mm),
                        **dict(spec.tool_keys)}
    else:
        data["tool"].update({"name": spec.shape, "body": spec.shape,
                             "true_tcp_mm": list(spec.true_tcp_mm),
                             "asymmetry": spec.asymmetry})
        if spec.shape != "stylus":
            data["tool"].pop("body_radius_mm", None)  # the shape's own default
    return SimCell.from_scene(scene_from_mapping(data))


async def run_once(spec: SceneSpec, config: ProcedureConfig, time_scale: float,
                   stored_tcp_mm: tuple[float, float, float] | None = None) -> dict[str, Any]:
    cell = build_cell(spec, time_scale)
    robot = SimRobot("robot", cell.controller)
    cameras = (SimCamera("x", cell, "x"), SimCamera("y", cell, "y"))
    await robot.connect()
    for cam in cameras:
        await cam.open()
    setup = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(NOMINAL_PPMM),
                      joint_limits=cell.controller.settings.limits)
    job = make_job(1, ToolSetup(1, NOMINAL_TCP_MM, stored_tcp_mm), robot, cameras, setup,
                   config)
    started = time.perf_counter()
    try:
        result = await job.run(lambda p: None)
    except Exception as exc:  # noqa: BLE001 - a failed run is a figure too
        await cell.stop()
        return {"ok": False, "error": f"{type(exc).__name__} {getattr(exc, 'code', '')}: {exc}"}
    wall = time.perf_counter() - started
    await cell.stop()
    error_um = (np.asarray(result.tcp_mm) - cell.true_tcp_mm) * 1000.0
    vision_s = result.details["timing_s"]["vision"]  # what the job waited for the pipeline
    behind = result.details.get("see_while_moving", {}).get("behind_moves", [])
    # behind a move: the cell would wait only for what the measurement takes longer than
    # the moves made meanwhile (the simulated moves are ~200x faster than the cell's)
    waiting_s = vision_s - sum(w for _, w, _ in behind) + sum(
        max(0.0, m - n * MOVE_S) for m, _, n in behind)
    poses = result.poses_used
    delivered_mpx = float(result.details["tip_window"]["delivered_mpx"])
    return {
        "ok": True,
        "error_um": float(np.linalg.norm(error_um)),
        "error_xyz_um": [round(float(v), 3) for v in error_um],
        "pairs": result.image_pairs,
        "pairs_per_pose": result.image_pairs / poses,
        "moves": result.robot_moves,
        "vision_s": result.details["phase_s"]["computing"],
        "waiting_s": waiting_s,
        "behind_pairs": len(behind),
        "limit_s": result.robot_moves * MOVE_S,
        "cycle_s": result.robot_moves * MOVE_S + result.image_pairs * EXPOSURE_S + waiting_s,
        # what the cameras sent (Mono8: MB), and its time on two GigE links in parallel
        "delivered_mpx": delivered_mpx,
        "transfer_s": delivered_mpx * 1e6 / 2 / GIGE_BYTES_S,
        "rms_um": (result.rms_mm or math.nan) * 1000.0,
        "tcp_mm": tuple(float(v) for v in result.tcp_mm),
        "moves_by_kind": dict(result.details.get("moves", {})),
        "wall_s": wall,
    }


def warm_up(spec: SceneSpec, time_scale: float) -> None:
    """One locate per view first, so that no procedure pays the imports and caches."""
    from pivotd.vision import locate

    cell = build_cell(spec, time_scale)
    for view in ("x", "y"):
        locate(cell.render_frame(view).image, view, 0.0, 0.0)


def summary(runs: list[dict[str, Any]]) -> dict[str, float]:
    ok = [r for r in runs if r["ok"]]
    if not ok:
        return {"failed": float(len(runs))}
    err = np.array([r["error_um"] for r in ok])
    return {
        "runs_ok": float(len(ok)),
        "failed": float(len(runs) - len(ok)),
        "error_max_um": float(err.max()),
        "error_rms_um": float(np.sqrt(np.mean(err ** 2))),
        "pairs_per_pose": float(np.mean([r["pairs_per_pose"] for r in ok])),
        "pairs_per_pose_max": float(np.max([r["pairs_per_pose"] for r in ok])),
        "moves": float(np.mean([r["moves"] for r in ok])),
        "vision_s": float(np.mean([r["vision_s"] for r in ok])),
        "waiting_s": float(np.mean([r["waiting_s"] for r in ok])),
        "behind_pairs": float(np.mean([r["behind_pairs"] for r in ok])),
        "limit_s": float(np.mean([r["limit_s"] for r in ok])),
        "cycle_s": float(np.mean([r["cycle_s"] for r in ok])),
        "cycle_to_limit": float(np.mean([r["cycle_s"] / r["limit_s"] for r in ok])),
        "cycle_s_max": float(np.max([r["cycle_s"] for r in ok])),
        "delivered_mpx": float(np.mean([r["delivered_mpx"] for r in ok])),
        "transfer_s": float(np.mean([r["transfer_s"] for r in ok])),
        "cycle_gige_s": float(np.mean([r["cycle_s"] + r["transfer_s"] for r in ok])),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--time-scale", type=float, default=200.0)
    parser.add_argument("--asymmetry", type=float, default=0.001,
                        help="largest tip out-of-roundness drawn (default 0.001)")
    parser.add_argument("--asymmetry-min", type=float, default=0.0,
                        help="smallest tip out-of-roundness drawn (default 0)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--shapes", choices=("classic", "tip-shapes"), default="classic",
                        help="the 4 classic shapes or config/scenes/tip-shapes.yaml's tools")
    args = parser.parse_args()
    specs = scene_specs(args.scenes, args.seed, args.asymmetry, args.asymmetry_min,
                        tip_shape_tools() if args.shapes == "tip-shapes" else None)
    warm_up(specs[0], args.time_scale)
    procedures = {"pivotd": ProcedureConfig(),
                  "no-overlap": replace(ProcedureConfig(), see_while_moving=False),
                  # the tip windows set on the cameras: fewer bytes over the cables
                  "on-camera": replace(ProcedureConfig(), tip_window=replace(
                      TipWindowSettings(), on_camera=True)),
                  "thesis": baseline_config(ProcedureConfig()),
                  # the same tool again, its first calibration (pivotd's) stored
                  "recal": ProcedureConfig()}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in procedures}
    print(f"{'scene':>5} {'shape':>8} {'true TCP - nominal (mm)':>26} {'asym':>6}  "
          f"{'procedure':>9} {'err um':>7} {'pairs/pose':>10} {'moves':>5} {'cycle s':>7}")
    for spec in specs:
        off = np.asarray(spec.true_tcp_mm) - NOMINAL_TCP_MM
        for name, config in procedures.items():
            stored = None
            if name == "recal":
                if not runs["pivotd"][-1]["ok"]:
                    continue
                stored = runs["pivotd"][-1]["tcp_mm"]
            r = asyncio.run(run_once(spec, config, args.time_scale, stored))
            runs[name].append(r)
            head = (f"{spec.index:>5} {spec.shape[:8]:>8} "
                    f"({off[0]:+.3f}, {off[1]:+.3f}, {off[2]:+.3f}) {spec.asymmetry:>6.4f}  "
                    f"{name:>9}")
            if r["ok"]:
                print(f"{head} {r['error_um']:>7.3f} {r['pairs_per_pose']:>10.3f} "
                      f"{r['moves']:>5d} {r['cycle_s']:>7.2f}", flush=True)
            else:
                print(f"{head} FAILED {r['error']}", flush=True)
    sums = {name: summary(rs) for name, rs in runs.items()}
    print()
    keys = ["error_max_um", "error_rms_um", "pairs_per_pose", "pairs_per_pose_max", "moves",
            "vision_s", "waiting_s", "behind_pairs", "limit_s", "cycle_s", "cycle_s_max",
            "cycle_to_limit", "delivered_mpx", "transfer_s", "cycle_gige_s", "failed"]
    print(f"{'figure':>20} {'pivotd':>10} {'no-overlap':>10} {'thesis':>10} {'ratio':>8} "
          f"{'target':>8} {'recal':>10} {'on-camera':>10}   (ratio: pivotd / thesis; recal: "
          f"pivotd again with its first result stored; on-camera: the tip windows set on the "
          f"cameras)")
    for key in keys:
        a, c, b, d, e = (sums[n].get(key, math.nan)
                         for n in ("pivotd", "no-overlap", "thesis", "recal", "on-camera"))
        ratio = a / b if b else math.nan
        target = TARGETS.get(key)
        print(f"{key:>20} {a:>10.3f} {c:>10.3f} {b:>10.3f} {ratio:>8.3f} "
              f"{'' if target is None else f'<= {target:g}':>8} {d:>10.3f} {e:>10.3f}")

    for name in ("pivotd", "recal", "thesis", "on-camera"):
        ok = [r for r in runs[name] if r["ok"]]
        kinds = sorted({k for r in ok for k in r["moves_by_kind"]})
        mean = {k: float(np.mean([r["moves_by_kind"].get(k, 0) for r in ok])) for k in kinds}
        print(f"{name:>10} moves by kind (mean): "
              + ", ".join(f"{k} {v:.2f}" for k, v in mean.items()))

    def meets(name: str) -> bool:
        return all(sums[name].get(k, math.inf) <= v for k, v in TARGETS.items()) \
            and sums[name].get("failed", 1) == 0 and len(runs[name]) == len(specs)

    met = meets("pivotd")
    print(f"\ntargets {'met' if met else 'MISSED'} ({len(specs)} scenes, seed {args.seed}, "
          f"tip asymmetry {args.asymmetry_min:g}..{args.asymmetry:g}); a re-calibration: "
          f"{'met' if meets('recal') else 'MISSED'}; on-camera windows: "
          f"{'met' if meets('on-camera') else 'MISSED'}")
    if args.json:
        print(json.dumps({"summary": sums, "runs": runs,
                          "scenes": [s.__dict__ for s in specs]}))
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
