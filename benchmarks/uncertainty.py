"""Uncertainty benchmark: is the reported 95 % bound on the TCP error honest?

    .venv/bin/python benchmarks/uncertainty.py [--runs-per-case 9] [--seed 13]
                                               [--scenes default realistic thesis-like]
                                               [--time-scale 1] [--json]
    .venv/bin/python benchmarks/uncertainty.py --families scale out-of-round no-correction
                                               [--runs-per-family 30] [--default-budget]

Families (``--families``): errors outside the noise model on the realistic scene, each with
the budget term that carries it configured (and the scene's 3 um backlash,
``uncertainty.budget.robot_backlash_mm``): ``scale`` (each linear axis' scale drawn
N(0, 500 ppm), the budget's robot_linear_scale_ppm 500), ``out-of-round`` (the tip r (1 + a
cos 2 (phi - angle)), |a| 1-3 %, any angle; the tool table's tip_roundness_mm = 2 |a| r),
``no-correction`` (residual_correction off, half the runs the thesis' plain procedure).
Per family the coverage of the bound over the successful runs with its Clopper-Pearson 95 %
interval (goal 95 +- 3 %); refusals (305/210/403 ...) are counted, not covered;
``--default-budget``: the same with the budget left at its default, each run's one line of
what the bound assumes printed.

Cases: each scene (config/scenes/<name>.yaml) x the four tool shapes (stylus, cone, cylinder,
needle), ``--runs-per-case`` runs each (default 9: 3 x 4 x 9 = 108 calibrations). Per run a
fresh scene seed (image noise, dust, the robot's unobserved error draws) and a true TCP drawn
off the nominal (0, 0, -120) mm as benchmarks/calibration.py does (0.1-0.5 mm across, 0.2-1.0
mm along). Every move takes 0.3 s simulated (``time_per_move_s``); frames 2448 x 1024 (the
scenes' optics and tip, a smaller sensor: ``--full-frames`` for 2448 x 2048). The pivot job runs in
process (pivotd.procedure.jobs.make_job with the sim robot and cameras, as
benchmarks/calibration.py), with the default ProcedureConfig except quality.max_u95_mm = 10
mm: every solution is kept, so the bound is tested on all of them, not only on those the gate
would pass (with the default gate 0.05 mm the thesis-like runs end in error 403).

Figures:
  * coverage: share of runs whose true 3-D TCP error |tcp - true| is inside the reported
    tcp_u95_mm (target 95 +- 3 % over all runs; per scene for information);
  * mean and RMS true error and mean reported u95 per scene; per-pose LSQ mean distance (the
    thesis' "mean error", Table 4: 36-138 um on its real cell);
  * error relative to the Cramer-Rao bound: RMS true error / sqrt(mean trace CRB), with the
    CRB of each run's pose set (pivotd.calibration.uncertainty.cramer_rao_tcp_mm2) for the
    noise the scene injects: per pose the vision noise (sigma_v, the pooled residual sigma of
    the default-scene runs of the same tool shape, where the robot error is seen by the
    encoders) plus the unobserved robot error propagated through the pose's Jacobian
    (linear sigma and backlash (b/2)^2 per linear axis, rotary sigma and (b/2)^2 per rotary
    axis and seat: poses between which an axis did not move share its draw, and the thermal
    drift's spread over the job, (rate T)^2 / 12 along its direction).
    Target <= 1.2x. Backlash and drift are not random noise, so the CRB with their variances
    is an approximation.
Exit status 1 when a target is missed or a run failed other than with a documented pivotd
error (a job that refuses with its error code, e.g. 401 when the tip leaves the short frame,
reports no TCP: it is counted and printed, not a wrong result).
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pivotd.calibration.camera_transform import NominalCameraMapping  # noqa: E402
from pivotd.calibration.uncertainty import (  # noqa: E402
    cramer_rao_tcp_mm2,
    pivot_jacobians,
    rotary_covariance_mm2,
    seat_groups,
)
from pivotd.configtools import load_yaml  # noqa: E402
from pivotd.drivers.sim.camera import SimCamera  # noqa: E402
from pivotd.drivers.sim.robot_driver import SimRobot  # noqa: E402
from pivotd.drivers.sim.scene import scene_from_mapping  # noqa: E402
from pivotd.drivers.sim.world import SimCell  # noqa: E402
from pivotd.errors import PivotdError  # noqa: E402
from pivotd.joints import Joints  # noqa: E402
from pivotd.kinematics import forward  # noqa: E402
from pivotd.procedure.config import ProcedureConfig, QualityGate  # noqa: E402
from pivotd.procedure.jobs import CellSetup, ToolSetup, make_job  # noqa: E402
from pivotd.resources import scenes_dir  # noqa: E402

NOMINAL_TCP_MM = (0.0, 0.0, -120.0)
NOMINAL_PPMM = 359.774
SHAPES = ("stylus", "cone", "cylinder", "needle")
SCENES = ("default", "realistic", "thesis-like")
MOVE_S = 0.3
TARGETS = {"coverage_low": 0.92, "coverage_high": 0.98, "crb_ratio": 1.2}


@dataclass(frozen=True)
class RunSpec:
    scene: str
    shape: str
    true_tcp_mm: tuple[float, float, float]
    seed: int


def run_specs(scenes: list[str], per_case: int, seed: int) -> list[RunSpec]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(per_case):
        for scene in scenes:
            for shape in SHAPES:
                across = rng.uniform(0.1, 0.5)
                angle = rng.uniform(0.0, 2 * math.pi)
                along = rng.uniform(0.2, 1.0) * rng.choice([-1.0, 1.0])
                tcp = (float(across * math.cos(angle)), float(across * math.sin(angle)),
                       float(NOMINAL_TCP_MM[2] - along))
                out.append(RunSpec(scene, shape, tcp, int(rng.integers(1, 2**31 - 1))))
    return out


def build_cell(spec: RunSpec, time_scale: float, small_frames: bool = True,
               changes: dict[str, Any] | None = None) -> SimCell:
    data: dict[str, Any] = copy.deepcopy(load_yaml(scenes_dir() / f"{spec.scene}.yaml"))
    data["seed"] = spec.seed
    data["time_scale"] = time_scale
    data["robot"].update({"time_per_move_s": MOVE_S, "settle_s": 0.0})
    data["tool"].update({"name": spec.shape, "body": spec.shape,
                         "true_tcp_mm": list(spec.true_tcp_mm)})
    if spec.shape != "stylus":
        data["tool"].pop("body_radius_mm", None)
    if small_frames:
        # 2448 x 1024 instead of 2448 x 2048: the same tip (360 px across) at half the
        # pixels, so >= 100 calibrations fit in 25 min on 2 shared cores
        for view in ("x", "y"):
            data["cameras"][view].update(height_px=1024)
    for section, values in (changes or {}).items():
        data.setdefault(section, {}).update(values)
    return SimCell.from_scene(scene_from_mapping(data))


def pose_covariances(cell: SimCell, joints: list[Joints], duration_s: float,
                     vision_sigma_mm: float) -> np.ndarray:
    """The covariance (3N x 3N, mm^2, base frame) of the stacked pivot positions the scene's
    noise gives: per pose the linear, vision and drift parts; the rotary error one draw per
    axis seat (poses between which an axis did not move share its error, the simulator's
    rule: pivotd.calibration.uncertainty.seat_groups)."""
    r = cell.scene.robot
    tcp = cell.true_tcp_mm
    geometry = cell.geometry
    lin_var = r.unobserved_repeatability_mm ** 2 + (r.backlash_mm / 2) ** 2 + vision_sigma_mm ** 2
    rot_var = r.unobserved_repeatability_deg ** 2 + (r.backlash_deg / 2) ** 2
    d = np.asarray(r.thermal_drift_direction, float)
    d = d / np.linalg.norm(d) if np.linalg.norm(d) > 0 else d
    drift_len = r.thermal_drift_um_per_min * 1e-3 / 60.0 * duration_s
    drift_cov = np.outer(d, d) * drift_len ** 2 / 12.0
    jac = pivot_jacobians(joints, tcp, geometry)  # mm per deg
    n = len(joints)
    out = rotary_covariance_mm2(jac, seat_groups(joints), rot_var)
    for i in range(n):
        out[3 * i:3 * i + 3, 3 * i:3 * i + 3] += lin_var * np.eye(3) + drift_cov
    return out


async def run_once(spec: RunSpec, config: ProcedureConfig, time_scale: float,
                   small_frames: bool = True, scene_changes: dict[str, Any] | None = None,
                   tip_roundness_mm: float | None = None) -> dict[str, Any]:
    cell = build_cell(spec, time_scale, small_frames, scene_changes)
    robot = SimRobot("robot", cell.controller)
    cameras = (SimCamera("x", cell, "x"), SimCamera("y", cell, "y"))
    await robot.connect()
    for cam in cameras:
        await cam.open()
    setup = CellSetup((0.0, 0.0, 0.0), NominalCameraMapping(NOMINAL_PPMM),
                      joint_limits=cell.controller.settings.limits)
    job = make_job(1, ToolSetup(1, NOMINAL_TCP_MM, tip_roundness_mm=tip_roundness_mm), robot,
                   cameras, setup, config)
    sim_t0 = cell.clock.now()
    started = time.perf_counter()
    try:
        result = await job.run(lambda p: None)
    except Exception as exc:  # noqa: BLE001 - a failed run is a figure too
        await cell.stop()
        return {"ok": False, "spec": spec.__dict__, "documented": isinstance(exc, PivotdError),
                "error": f"{type(exc).__name__} {getattr(exc, 'code', '')}: {exc}"}
    wall = time.perf_counter() - started
    sim_duration = cell.clock.now() - sim_t0
    await cell.stop()
    err = np.asarray(result.tcp_mm) - cell.true_tcp_mm
    poses = result.details["poses"]
    joints = [Joints.from_array(np.asarray(p["joints"], float)) for p in poses]
    sol = result.details["solution"]
    return {
        "ok": True, "spec": spec.__dict__, "cell": cell, "joints": joints,
        "sim_duration_s": sim_duration,
        "error_mm": float(np.linalg.norm(err)), "error_xyz_mm": err.tolist(),
        "u95_mm": float(result.tcp_u95_mm), "sigma_mm": list(result.tcp_sigma_mm),
        "residual_sigma_mm": result.details["uncertainty"]["residual_sigma_mm"],
        "mean_distance_mm": sol["mean_distance_mm"], "max_distance_mm": sol["max_distance_mm"],
        "condition_number": sol["condition_number"], "wall_s": wall,
        "pairs": result.image_pairs,
        "assumptions": result.details["uncertainty"].get("assumptions", ""),
    }


# --- the families outside the noise model: each with the budget term that carries it -------
FAMILIES = ("scale", "out-of-round", "no-correction")
#: the scale family: each linear axis' scale drawn N(0, this) (ppm), the budget given the same
SCALE_PPM = 500.0
#: the out-of-round family: |asymmetry| drawn in this range (relative), any orientation
ASYMMETRY = (0.01, 0.03)


def coverage_interval(inside: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a coverage of ``inside`` in ``runs`` (fractions)."""
    from scipy.stats import beta

    if runs == 0:
        return (0.0, 1.0)
    a = (1 - level) / 2
    lo = 0.0 if inside == 0 else float(beta.ppf(a, inside, runs - inside + 1))
    hi = 1.0 if inside == runs else float(beta.ppf(1 - a, inside + 1, runs - inside))
    return lo, hi


def family_run(family: str, rng: np.random.Generator, default_budget: bool
               ) -> tuple[dict[str, Any], ProcedureConfig, float | None]:
    """(scene changes, config, tip_roundness_mm) of one run of ``family`` on the realistic
    scene, the right budget configured (the scene's backlash and the family's term) unless
    ``default_budget``."""
    from dataclasses import replace

    base = ProcedureConfig(quality=QualityGate(max_u95_mm=10.0))
    robot = load_yaml(scenes_dir() / "realistic.yaml")["robot"]
    play = float(robot.get("backlash_mm", 0.0))
    budget = replace(base.uncertainty.budget, robot_backlash_mm=(play, play, play))
    changes: dict[str, Any] = {}
    roundness = None
    if family == "scale":
        scale = np.clip(rng.normal(0.0, SCALE_PPM * 1e-6, 3), -0.0099, 0.0099)
        changes["robot"] = {"geometry": {"linear_axes": np.diag(1.0 + scale).tolist()}}
        budget = replace(budget, robot_linear_scale_ppm=(SCALE_PPM,) * 3)
    elif family == "out-of-round":
        a = float(rng.uniform(*ASYMMETRY) * rng.choice([-1.0, 1.0]))
        changes["tool"] = {"asymmetry": a, "asymmetry_angle_deg": float(rng.uniform(-90, 90))}
        roundness = 2.0 * abs(a) * 0.5  # largest minus smallest radius of the 0.5 mm tip
    config = replace(base, uncertainty=replace(base.uncertainty, budget=budget))
    if family == "no-correction":
        # half the runs the thesis' plain procedure, half the correction merely off
        config = (config.thesis_baseline() if rng.random() < 0.5
                  else replace(config, residual_correction=False))
    if default_budget:
        config = replace(config, uncertainty=base.uncertainty)
        roundness = None
    return changes, config, roundness


def run_families(families: list[str], runs_per_family: int, seed: int, time_scale: float,
                 small_frames: bool, default_budget: bool) -> int:
    """Coverage of the bound per family with its Clopper-Pearson interval (target 95 +- 3 %
    with the right budget); with ``default_budget`` the assumptions line each run printed."""
    rng = np.random.default_rng(seed)
    print(f"{'family':>14} {'#':>3} {'err um':>8} {'u95 um':>8} {'in':>3}  outcome")
    rows: dict[str, dict[str, Any]] = {}
    started = time.perf_counter()
    for family in families:
        inside = ok = refused = 0
        assumptions: set[str] = set()
        for i in range(runs_per_family):
            changes, config, roundness = family_run(family, rng, default_budget)
            spec = run_specs(["realistic"], 1, int(rng.integers(1, 2**31 - 1)))[0]
            r = asyncio.run(run_once(spec, config, time_scale, small_frames, changes,
                                     roundness))
            if not r["ok"]:
                refused += 1
                print(f"{family:>14} {i + 1:>3} {'':>8} {'':>8} {'':>3}  refused: {r['error']}",
                      flush=True)
                continue
            ok += 1
            hit = r["error_mm"] <= r["u95_mm"]
            inside += hit
            assumptions.add(r["assumptions"])
            print(f"{family:>14} {i + 1:>3} {r['error_mm'] * 1e3:>8.2f} "
                  f"{r['u95_mm'] * 1e3:>8.2f} {'y' if hit else 'N':>3}", flush=True)
        lo, hi = coverage_interval(inside, ok)
        rows[family] = {"runs": runs_per_family, "successes": ok, "refused": refused,
                        "inside": inside, "coverage": inside / ok if ok else None,
                        "interval": [lo, hi], "assumptions": sorted(assumptions)}
    print()
    print(f"{'family':>14} {'runs':>5} {'refused':>8} {'coverage':>9} {'95 % interval':>16}")
    met = True
    for family, row in rows.items():
        cov = row["coverage"]
        text = "n/a" if cov is None else f"{cov * 100:.1f} %"
        lo, hi = row["interval"]
        print(f"{family:>14} {row['runs']:>5} {row['refused']:>8} {text:>9} "
              f"[{lo * 100:5.1f}, {hi * 100:5.1f}] %")
        for line in row["assumptions"]:
            print(f"{'':>16}{line or 'bound assumes nothing beyond its model'}")
        # the goal 95 +- 3 % must lie within what the runs allow
        met = met and cov is not None and lo <= 0.98 and hi >= 0.92
    print(f"\n{time.perf_counter() - started:.0f} s; {'default' if default_budget else 'right'} "
          f"budget: goal 95 +- 3 % within every family's interval: {'yes' if met else 'NO'}")
    return 0 if met or default_budget else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs-per-case", type=int, default=9)
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    # real time: the simulated clock runs while the vision computes, so at a faster scale a
    # job would last many simulated minutes and the scenes' thermal drift (um per simulated
    # minute) would grow far beyond what a real ~20 s calibration sees
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--full-frames", action="store_true",
                        help="the scenes' 2448 x 2048 frames (default: 2448 x 1024, faster)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--families", nargs="+", choices=FAMILIES, default=None,
                        help="instead of the scenes x shapes cases: the families outside the "
                             "noise model on the realistic scene, the right budget configured")
    parser.add_argument("--runs-per-family", type=int, default=30)
    parser.add_argument("--default-budget", action="store_true",
                        help="the families with the budget left at its default (the bound "
                             "then names what it assumes)")
    args = parser.parse_args()
    if args.families:
        return run_families(args.families, args.runs_per_family, args.seed, args.time_scale,
                            not args.full_frames, args.default_budget)
    if "default" not in args.scenes:
        parser.error("the default scene is needed (it measures the vision noise for the CRB)")
    # the motion check as configured by default (its stem direction is good to ~1 deg on
    # these short frames too: benchmarks/stem.py)
    config = ProcedureConfig(quality=QualityGate(max_u95_mm=10.0))
    specs = run_specs(args.scenes, args.runs_per_case, args.seed)
    # the default scene first: its residuals give the vision noise per shape
    specs.sort(key=lambda s: args.scenes.index(s.scene) if s.scene != "default" else -1)
    runs: list[dict[str, Any]] = []
    started = time.perf_counter()
    print(f"{'#':>4} {'scene':>11} {'shape':>8} {'err um':>8} {'u95 um':>8} {'in':>3} "
          f"{'mean d um':>9} {'wall s':>6}")
    for i, spec in enumerate(specs, 1):
        r = asyncio.run(run_once(spec, config, args.time_scale, not args.full_frames))
        runs.append(r)
        if r["ok"]:
            inside = r["error_mm"] <= r["u95_mm"]
            print(f"{i:>4} {spec.scene:>11} {spec.shape:>8} {r['error_mm'] * 1e3:>8.2f} "
                  f"{r['u95_mm'] * 1e3:>8.2f} {'y' if inside else 'N':>3} "
                  f"{r['mean_distance_mm'] * 1e3:>9.2f} {r['wall_s']:>6.1f}", flush=True)
        else:
            print(f"{i:>4} {spec.scene:>11} {spec.shape:>8} FAILED {r['error']}", flush=True)
    elapsed = time.perf_counter() - started

    # vision noise per shape: pooled residual sigma of the default-scene runs
    vision: dict[str, float] = {}
    for shape in SHAPES:
        s = [r["residual_sigma_mm"] for r in runs
             if r["ok"] and r["spec"]["scene"] == "default" and r["spec"]["shape"] == shape]
        vision[shape] = float(np.sqrt(np.mean(np.square(s)))) if s else 0.0
    for r in runs:
        if not r["ok"]:
            continue
        cov = pose_covariances(r["cell"], r["joints"], r["sim_duration_s"],
                               vision[r["spec"]["shape"]])
        poses = np.stack([forward(j) for j in r["joints"]])
        crb = cramer_rao_tcp_mm2(poses, cov)
        r["crb_rms_mm"] = float(math.sqrt(np.trace(crb)))
        del r["cell"], r["joints"]

    ok = [r for r in runs if r["ok"]]
    summary: dict[str, Any] = {"runs": len(runs), "failed": len(runs) - len(ok),
                               "failed_undocumented": sum(1 for r in runs if not r["ok"]
                                                          and not r.get("documented")),
                               "elapsed_s": round(elapsed, 1), "vision_sigma_um":
                               {k: round(v * 1e3, 4) for k, v in vision.items()}}
    print()
    print(f"{'scene':>11} {'runs':>5} {'coverage':>9} {'mean err um':>11} {'rms err um':>10} "
          f"{'mean u95 um':>11} {'LSQ mean d um':>13} {'CRB rms um':>10} {'err/CRB':>8}")
    per_scene = {}
    for scene in args.scenes + ["all"]:
        rs = [r for r in ok if scene == "all" or r["spec"]["scene"] == scene]
        if not rs:
            continue
        err = np.array([r["error_mm"] for r in rs])
        u95 = np.array([r["u95_mm"] for r in rs])
        crb = np.array([r["crb_rms_mm"] for r in rs])
        d = np.array([r["mean_distance_mm"] for r in rs])
        row = {
            "runs": len(rs), "coverage": float(np.mean(err <= u95)),
            "mean_error_um": float(err.mean() * 1e3),
            "rms_error_um": float(np.sqrt(np.mean(err ** 2)) * 1e3),
            "mean_u95_um": float(u95.mean() * 1e3),
            "lsq_mean_distance_um": float(d.mean() * 1e3),
            "lsq_mean_distance_range_um": [float(d.min() * 1e3), float(d.max() * 1e3)],
            "crb_rms_um": float(np.sqrt(np.mean(crb ** 2)) * 1e3),
        }
        row["error_over_crb"] = row["rms_error_um"] / row["crb_rms_um"]
        per_scene[scene] = row
        print(f"{scene:>11} {row['runs']:>5} {row['coverage'] * 100:>8.1f}% "
              f"{row['mean_error_um']:>11.2f} {row['rms_error_um']:>10.2f} "
              f"{row['mean_u95_um']:>11.2f} {row['lsq_mean_distance_um']:>13.2f} "
              f"{row['crb_rms_um']:>10.2f} {row['error_over_crb']:>8.2f}")
    summary["scenes"] = per_scene
    overall = per_scene.get("all", {})
    # the CRB target is judged where the robot's noise dominates: on the default cell the
    # error is the vision's ~1 um systematic bias (not noise), which no estimator can beat
    worst_crb = max((v["error_over_crb"] for k, v in per_scene.items()
                     if k not in ("all", "default")), default=math.inf)
    coverage = overall.get("coverage", 0.0)
    met = (TARGETS["coverage_low"] <= coverage <= TARGETS["coverage_high"]
           and worst_crb <= TARGETS["crb_ratio"] and summary["failed_undocumented"] == 0)
    print(f"\ncoverage {coverage * 100:.1f} % (target 95 +- 3 %), worst error/CRB "
          f"{worst_crb:.2f} (target <= 1.2; scenes with robot error), {summary['failed']} failed "
          f"({summary['failed_undocumented']} without a documented error code), "
          f"{elapsed:.0f} s: targets {'met' if met else 'MISSED'}")
    print(f"vision noise per coordinate (default scene, um): {summary['vision_sigma_um']}")
    if args.json:
        print(json.dumps({"summary": summary, "runs": runs}, default=str))
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
