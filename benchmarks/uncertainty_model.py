"""Uncertainty benchmark at the solve level: thousands of pivot calibrations in a minute.

    .venv/bin/python benchmarks/uncertainty_model.py [--runs 400] [--seed 13]
                                                     [--scenes realistic thesis-like default]

benchmarks/uncertainty.py runs the whole job on the rendered simulated cell (108 runs in ~20
min, a coverage known to +-2 %). This one keeps what decides the coverage and drops the
pictures: the pivot job's poses (the planner's plan, reoriented about a TCP estimate off by a
few um, one servo move per pose), the simulated robot's unobserved error from the very model
the simulator uses (pivotd.drivers.sim.unobserved.UnobservedErrorModel with the scene's
``robot.unobserved_*``, ``backlash_*``, ``thermal_drift_*``; one pose every 2.5 s of
simulated time), the vision as isotropic noise of ``--vision-um`` per coordinate (the
default-scene residuals: 0.15 um), and the daemon's own solve and uncertainty
(pivotd.calibration.tcp.solve_tcp, pivotd.calibration.uncertainty.estimate_with_uncertainty).

Cases, per scene:
  * plan "alternating": the planner's order (every rotary axis moves between poses);
  * plan "held": the same orientations ordered by tilt level (an order the planner does not make)
    (0, 0, 45, 45, 45, 0, 0, 45: poses 1-2, 3-5, 6-7 share a tilt seat and its error);
  * model "seats": the daemon's uncertainty (one rotary error per axis seat);
  * model "blind": the same with every pose taken as re-seated (an independent-pose model).
Figures: coverage (share of runs with the true 3-D TCP error inside tcp_u95_mm, target
95 +- 3 %), RMS error, mean u95, the Cramer-Rao bound of each run's poses for the injected
noise (with the seats' correlation; backlash and drift entered as variances) and the ratio.
Exit status 1 when the daemon's case (alternating, seats) misses a target on a scene with
robot error.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import pivotd.calibration.uncertainty as unc  # noqa: E402
from pivotd.calibration.planner import plan_orientations  # noqa: E402
from pivotd.calibration.tcp import solve_tcp  # noqa: E402
from pivotd.configtools import load_yaml  # noqa: E402
from pivotd.drivers.sim.scene import scene_from_mapping  # noqa: E402
from pivotd.drivers.sim.unobserved import UnobservedErrorModel, UnobservedRobotError  # noqa: E402
from pivotd.joints import Joints  # noqa: E402
from pivotd.kinematics import IDEAL_GEOMETRY, forward, reorient_about_point  # noqa: E402
from pivotd.procedure.config import ProcedureConfig  # noqa: E402
from pivotd.resources import scenes_dir  # noqa: E402

POSE_INTERVAL_S = 2.5
#: the daemon's seat model (the "blind" case replaces it in the uncertainty module only)
SEATS = unc.seat_groups
TARGETS = {"coverage_low": 0.92, "coverage_high": 0.98, "crb_ratio": 1.2}


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def daemon_plan() -> tuple[tuple[float, float], ...]:
    """The pivot job's default plan (config/pivotd.yaml: 8 poses, tilt 0..45 deg)."""
    cfg = ProcedureConfig()
    return plan_orientations(cfg.poses, tuple(cfg.planner.azimuth_range_deg),
                             tilt_limits_deg=tuple(cfg.planner.tilt_range_deg),
                             imaging_tilt_max_deg=cfg.safety.max_tilt_deg,
                             reference=(cfg.planner.reference_azimuth_deg, 0.0))


def held_plan(plan: tuple[tuple[float, float], ...]) -> list[tuple[float, float]]:
    """The same orientations with the tilt held over runs of poses (poses share a seat)."""
    low = [o for o in plan[1:] if o[1] == plan[0][1]]
    high = [o for o in plan[1:] if o[1] != plan[0][1]]
    return [plan[0], low[0], high[0], high[1], high[2], low[1], low[2], *high[3:], *low[3:]]


def simulate(plan: Any, error: UnobservedRobotError, vision_mm: float,
             rng: np.random.Generator, tcp_true: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, list[Joints], UnobservedErrorModel]:
    """One pivot job: reported poses (N, 4, 4), measured residuals (N, 3), reported joints."""
    clock = _Clock()
    model = UnobservedErrorModel(error, IDEAL_GEOMETRY, clock, int(rng.integers(2**31)))
    goal = np.array([0.0, 0.0, 120.0, 0.0, 0.0])
    poses, residuals, joints = [], [], []
    ref_tip = np.zeros(3)
    for i, (az, tilt) in enumerate(plan):
        # reoriented about an estimate a few um off the truth, then one servo move
        estimate = tcp_true + (rng.normal(0.0, 0.003, 3) if i else 0.0)
        target = reorient_about_point(estimate, np.zeros(3), az, tilt).as_array()
        for step in (target, target + np.r_[rng.normal(0.0, 0.004, 3), 0.0, 0.0]):
            model.on_move(0, goal, step)
            goal = step
        clock.t += POSE_INTERVAL_S
        reported = Joints.from_array(goal)
        true = model.apply(reported)
        T = forward(true)
        tip = T[:3, :3] @ tcp_true + T[:3, 3]
        if i == 0:
            ref_tip = tip
        noise = rng.normal(0.0, vision_mm, 3) if i else np.zeros(3)
        poses.append(forward(reported))
        residuals.append(tip - ref_tip + noise)
        joints.append(reported)
    return np.stack(poses), np.stack(residuals), joints, model


def crb_trace(P: np.ndarray, R: np.ndarray, joints: list[Joints], error: UnobservedRobotError,
              vision_mm: float, tcp: np.ndarray) -> float:
    lin = error.unobserved_repeatability_mm ** 2 + (error.backlash_mm / 2) ** 2 + vision_mm ** 2
    rot = error.unobserved_repeatability_deg ** 2 + (error.backlash_deg / 2) ** 2
    d = np.asarray(error.thermal_drift_direction, float)
    d = d / np.linalg.norm(d) if np.linalg.norm(d) > 0 else d
    drift = error.thermal_drift_um_per_min * 1e-3 / 60 * POSE_INTERVAL_S * len(joints)
    J = unc.pivot_jacobians(joints, tcp, IDEAL_GEOMETRY)
    C = unc.rotary_covariance_mm2(J, SEATS(joints), rot)
    for i in range(len(joints)):
        C[3 * i:3 * i + 3, 3 * i:3 * i + 3] += lin * np.eye(3) + np.outer(d, d) * drift ** 2 / 12
    C += np.eye(C.shape[0]) * 1e-12  # the reference pose has no vision noise
    Pc = P.copy()
    Pc[:, :3, 3] -= R
    return float(np.trace(unc.cramer_rao_tcp_mm2(Pc, C)))


def run_case(plan: Any, error: UnobservedRobotError, vision_mm: float, runs: int, seed: int,
             blind: bool) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    if blind:
        unc.seat_groups = lambda joints: np.arange(2 * len(joints)).reshape(-1, 2)
    try:
        errors, bounds, crbs = [], [], []
        for _ in range(runs):
            across, angle = rng.uniform(0.1, 0.5), rng.uniform(0.0, 2 * math.pi)
            tcp = np.array([across * math.cos(angle), across * math.sin(angle),
                            -120.0 - rng.uniform(-1.0, 1.0)])
            P, R, joints, _ = simulate(plan, error, vision_mm, rng, tcp)
            sol = solve_tcp(P, R)
            sol, u = unc.estimate_with_uncertainty(sol, P, R, joints, IDEAL_GEOMETRY)
            errors.append(float(np.linalg.norm(np.asarray(sol.tcp_mm) - tcp)))
            bounds.append(float(u.u95_mm) if u is not None else 0.0)
            crbs.append(crb_trace(P, R, joints, error, vision_mm, tcp))
    finally:
        unc.seat_groups = SEATS
    e, b = np.array(errors), np.array(bounds)
    rms = float(np.sqrt(np.mean(e ** 2)))
    crb = float(np.sqrt(np.mean(crbs)))
    return {"coverage": float(np.mean(e <= b)), "rms_um": rms * 1e3,
            "mean_u95_um": float(b.mean() * 1e3), "crb_um": crb * 1e3,
            "ratio": rms / crb if crb > 0 else math.inf}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=400)
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--scenes", nargs="+", default=["realistic", "thesis-like", "default"])
    parser.add_argument("--vision-um", type=float, default=0.15)
    args = parser.parse_args()
    plan = daemon_plan()
    plans = {"alternating": list(plan), "held": held_plan(plan)}
    print(f"plan alternating: {plans['alternating']}\nplan held:        {plans['held']}\n")
    print(f"{'scene':>11} {'plan':>11} {'model':>6} {'coverage':>9} {'rms um':>8} "
          f"{'u95 um':>8} {'CRB um':>8} {'err/CRB':>8}")
    missed = []
    for scene in args.scenes:
        robot = scene_from_mapping(load_yaml(scenes_dir() / f"{scene}.yaml")).robot
        error = UnobservedRobotError.from_section(robot)
        for plan_name, pl in plans.items():
            for blind in (False, True):
                r = run_case(pl, error, args.vision_um * 1e-3, args.runs, args.seed, blind)
                model = "blind" if blind else "seats"
                print(f"{scene:>11} {plan_name:>11} {model:>6} {r['coverage'] * 100:>8.1f}% "
                      f"{r['rms_um']:>8.2f} {r['mean_u95_um']:>8.2f} {r['crb_um']:>8.2f} "
                      f"{r['ratio']:>8.2f}", flush=True)
                if plan_name == "alternating" and not blind and not error.is_zero:
                    if not (TARGETS["coverage_low"] <= r["coverage"] <= TARGETS["coverage_high"]
                            and r["ratio"] <= TARGETS["crb_ratio"]):
                        missed.append(scene)
    print(f"\ndaemon's case (alternating plan, seat model): targets "
          f"{'MISSED on ' + ', '.join(missed) if missed else 'met'} (coverage 95 +- 3 %, "
          f"error / CRB <= 1.2; scenes with robot error)")
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
