"""Pose planner: the orientations (azimuth, tilt) of a pivot calibration.

Pure functions, no I/O; angles in deg.

The stacked system [R_i  -I] [tcp; pivot] = -t_i depends on the orientations only through the
rotations, and A^T A = [[K I, -S^T], [-S, K I]] with S = sum R_i. Its eigenvalues are
K +- sigma_j(S), so the singular values of A are sqrt(K +- sigma_j(S)) and

    cond(A) = sqrt((K + ||S||_2) / (K - ||S||_2)).

Minimising the condition number is minimising the spectral norm of the sum of the rotations,
which also minimises the worst-case variance of the TCP ((A^T A)^-1's TCP block is
(K I - S^T S / K)^-1). For the 5-axis robot, R = Rz(a) Ry(t), whose bottom row
(-sin t, 0, cos t) does not depend on the azimuth: with tilts confined to [-1, 50] deg,
||S|| >= K cos(51 deg / 2) and the best sets put half of the poses at each tilt limit, with
evenly spread azimuths within each half (see docs/calibration-math.md). The planner starts
from that structure, polishes it with a bounded local optimiser (deterministic), and orders
the poses so that every prefix of 4 or more poses is as well conditioned as it can be (the
procedure re-estimates the TCP after 4 poses).

The order also makes every rotary axis move between consecutive poses wherever the set allows
(MIN_AXIS_MOVE_DEG): a robot axis that does not move keeps its positioning error (backlash,
gear seating; the simulated cell's unobserved error follows that rule), so poses that share a
tilt share one tilt error. Such a shared error is a bias of that group, which no number of
poses averages out and the residuals hardly show; alternating the tilt levels gives every
pose its own draw (benchmarks/uncertainty.py: RMS TCP error 13.2 -> 9.9 um on the realistic
cell). pivotd/calibration/uncertainty.py still models shared seats where a plan has them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.optimize import minimize

from pivotd.kinematics import IDEAL_GEOMETRY, RobotGeometry

Orientation = tuple[float, float]

#: a rotary axis that moves less than this between consecutive poses (deg) counts as held
MIN_AXIS_MOVE_DEG = 1.0
#: longest step between consecutive poses the order aims for (|d azimuth| + |d tilt|, deg):
#: under the motion guard's default reorientation limit (safety.max_move.reorient.deg, 200)
DEFAULT_MAX_STEP_DEG = 180.0


def _rotation(geometry: RobotGeometry, azimuth_deg: float, tilt_deg: float) -> np.ndarray:
    return geometry.orientation_part(azimuth_deg, tilt_deg)[:3, :3]


def _condition_from_sum(S: np.ndarray, k: int) -> float:
    s = float(np.linalg.norm(S, 2))
    gap = k - s
    if gap <= 1e-12 * k:
        return float("inf")
    return float(np.sqrt((k + s) / gap))


def stacked_condition_number(
    orientations: Sequence[Orientation], geometry: RobotGeometry = IDEAL_GEOMETRY
) -> float:
    """Condition number of the stacked TCP system for these (azimuth, tilt) orientations
    (inf when rank deficient, e.g. fewer than 3 distinct orientations)."""
    if len(orientations) == 0:
        return float("inf")
    S = sum(_rotation(geometry, a, t) for a, t in orientations)
    return _condition_from_sum(np.asarray(S), len(orientations))


def _azimuths(n: int, lo: float, hi: float, phase: float) -> list[float]:
    """n azimuths spread evenly over [lo, hi]; a full circle excludes the duplicate end."""
    if n <= 0:
        return []
    if hi - lo >= 360.0:
        step = 360.0 / n
        return [lo + (phase + i) * step for i in range(n)]
    if n == 1:
        return [0.5 * (lo + hi)]
    step = (hi - lo) / (n - 1)
    return [lo + i * step for i in range(n)]


def evenly_spaced_orientations(
    k: int = 8, azimuth_range_deg: tuple[float, float] = (0.0, 360.0), tilt_deg: float = 50.0,
) -> tuple[Orientation, ...]:
    """The naive plan: the reference (0, 0), then k - 1 poses at one tilt with evenly spaced
    azimuths (the baseline the planner is compared with)."""
    lo, hi = azimuth_range_deg
    return ((0.0, 0.0),) + tuple((a, tilt_deg) for a in _azimuths(k - 1, lo, hi, 0.0))


def _tilt_levels(orientations: Sequence[Orientation]) -> list[int]:
    """Cluster index per orientation: tilts within MIN_AXIS_MOVE_DEG of a level's first
    member share that level (a move between them would not re-seat the tilt axis)."""
    levels: list[float] = []
    out = []
    for _, t in orientations:
        for i, level in enumerate(levels):
            if abs(t - level) < MIN_AXIS_MOVE_DEG:
                out.append(i)
                break
        else:
            levels.append(t)
            out.append(len(levels) - 1)
    return out


def _unavoidable_holds(last_level: int, remaining_levels: Sequence[int]) -> int:
    """The fewest consecutive pairs at one tilt level any order of ``remaining_levels`` can
    have when it follows a pose at ``last_level``: the most common level needs a pose of
    another level between any two of its poses (and after the last pose when it is that
    level too)."""
    if not remaining_levels:
        return 0
    counts: dict[int, int] = {}
    for level in remaining_levels:
        counts[level] = counts.get(level, 0) + 1
    top = max(counts, key=lambda lv: (counts[lv], lv == last_level))
    others = len(remaining_levels) - counts[top]
    gaps = others + (0 if top == last_level else 1)
    return max(0, counts[top] - gaps)


def _joint_step_deg(a: Orientation, b: Orientation) -> float:
    """|d azimuth| + |d tilt| (deg): the rotation of a reorientation as the motion guard
    measures it (safety.max_move.reorient.deg)."""
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def _order_prefix_conditioned(
    orientations: list[Orientation], geometry: RobotGeometry,
    max_step_deg: float = math.inf, alternate: bool = True,
) -> list[Orientation]:
    """Reference first; then greedily the next pose by, in turn: no step over
    ``max_step_deg`` (_joint_step_deg); with ``alternate`` the fewest tilt holds (the next
    pose at the previous pose's tilt level, plus those the remaining poses could no longer
    avoid, _unavoidable_holds) and azimuth holds (MIN_AXIS_MOVE_DEG); the best-conditioned
    prefix; the largest rotation from the poses already chosen (this breaks the tie of the
    rank-deficient second pose); input order."""
    rots = [_rotation(geometry, a, t) for a, t in orientations]
    level = _tilt_levels(orientations)
    chosen = [0]
    S = rots[0].copy()
    rest = list(range(1, len(orientations)))
    while rest:
        best_key: tuple[int, int, float, float, int] | None = None
        best_j = rest[0]
        last = chosen[-1]
        for j in rest:
            others = [level[i] for i in rest if i != j]
            too_long = int(_joint_step_deg(orientations[last], orientations[j]) > max_step_deg)
            holds = (int(level[j] == level[last])
                     + int(abs(orientations[j][0] - orientations[last][0]) < MIN_AXIS_MOVE_DEG)
                     + _unavoidable_holds(level[j], others)) if alternate else 0
            c = _condition_from_sum(S + rots[j], len(chosen) + 1)
            angle = min(
                np.arccos(np.clip((np.trace(rots[i].T @ rots[j]) - 1) / 2, -1, 1))
                for i in chosen
            )
            key = (too_long, holds, c, -round(float(angle), 9), j)
            if best_key is None or key < best_key:
                best_key, best_j = key, j
        chosen.append(best_j)
        S += rots[best_j]
        rest.remove(best_j)
    return [orientations[i] for i in chosen]


def plan_orientations(
    k: int = 8,
    azimuth_range_deg: tuple[float, float] = (0.0, 360.0),
    tilt_limits_deg: tuple[float, float] = (-1.0, 61.0),
    imaging_tilt_max_deg: float = 50.0,
    reference: Orientation = (0.0, 0.0),
    geometry: RobotGeometry = IDEAL_GEOMETRY,
    decimals: int = 2,
    max_step_deg: float = DEFAULT_MAX_STEP_DEG,
) -> tuple[Orientation, ...]:
    """K orientations (azimuth, tilt) in deg, the reference first, minimising the stacked
    system's condition number (stacked_condition_number) within the azimuth range and the
    tilt range [tilt_limits_deg[0], min(tilt_limits_deg[1], imaging_tilt_max_deg)].
    Ordered (_order_prefix_conditioned) so consecutive poses move every rotary axis and no
    step is longer than ``max_step_deg`` (|d azimuth| + |d tilt|) where the set allows; when
    alternating would need a longer step, the order without alternation is used if it keeps
    within. Deterministic; angles rounded to `decimals` places.
    """
    if k < 4:
        raise ValueError(f"a TCP solve needs at least 4 orientations, k = {k}")
    a_lo, a_hi = map(float, azimuth_range_deg)
    t_lo = float(tilt_limits_deg[0])
    t_hi = float(min(tilt_limits_deg[1], imaging_tilt_max_deg))
    if not (a_lo < a_hi and t_lo < t_hi):
        raise ValueError(
            f"empty range: azimuth {a_lo}..{a_hi} deg, tilt {t_lo}..{t_hi} deg"
        )
    ref_a, ref_t = map(float, reference)
    if not (t_lo <= ref_t <= t_hi):
        raise ValueError(f"reference tilt {ref_t} deg is outside {t_lo}..{t_hi} deg")
    if not (a_lo <= ref_a <= a_hi):
        raise ValueError(f"reference azimuth {ref_a} deg is outside {a_lo}..{a_hi} deg")

    def assemble(v: np.ndarray) -> list[Orientation]:
        n = k - 1
        return [(ref_a, ref_t)] + [(float(a), float(t)) for a, t in zip(v[:n], v[n:],
                                                                        strict=True)]

    def objective(v: np.ndarray) -> float:
        c = stacked_condition_number(assemble(v), geometry)
        return c if np.isfinite(c) else 1e12

    bounds = [(a_lo, a_hi)] * (k - 1) + [(t_lo, t_hi)] * (k - 1)
    best_v: np.ndarray | None = None
    best_c = np.inf
    # structured starts: n_hi poses at the upper tilt, the rest (with the reference) at the
    # lower one, each group's azimuths evenly spread, the groups interleaved
    for n_hi in sorted({k // 2, (k + 1) // 2, k // 2 - 1} - {0, k}):
        n_lo = k - 1 - n_hi
        lows = _azimuths(n_lo + 1, a_lo, a_hi, 0.0)[1:]
        highs = _azimuths(n_hi, a_lo, a_hi, 0.5)
        v0 = np.array(lows + highs + [t_lo] * n_lo + [t_hi] * n_hi, dtype=float)
        c = objective(v0)
        if c < best_c - 1e-12:
            best_c, best_v = c, v0
    assert best_v is not None
    # polish the best structured set; keep the round structured numbers unless the optimiser
    # finds a clearly better set (it does when the ranges are narrow or the geometry is off)
    polished = _polish(objective, best_v, bounds)
    if objective(polished) < best_c * (1.0 - 1e-3):
        best_v = polished
    assert best_v is not None
    v = np.round(best_v, decimals)
    v[: k - 1] = np.clip(v[: k - 1], a_lo, a_hi)
    v[k - 1:] = np.clip(v[k - 1:], t_lo, t_hi)
    ordered = _order_prefix_conditioned(assemble(v), geometry, max_step_deg)
    if _longest_step(ordered) > max_step_deg:
        plain = _order_prefix_conditioned(assemble(v), geometry, max_step_deg, alternate=False)
        if _longest_step(plain) < _longest_step(ordered):
            ordered = plain
    return tuple((round(a, decimals) + 0.0, round(t, decimals) + 0.0) for a, t in ordered)


def _longest_step(orientations: Sequence[Orientation]) -> float:
    pairs = zip(orientations, orientations[1:], strict=False)
    return max((_joint_step_deg(a, b) for a, b in pairs), default=0.0)


def _polish(
    objective: Callable[[np.ndarray], float], v0: np.ndarray,
    bounds: list[tuple[float, float]],
) -> np.ndarray:
    """Bounded local optimisation (L-BFGS-B, numerical gradient); deterministic."""
    r = minimize(objective, v0, method="L-BFGS-B", bounds=bounds, options={"maxiter": 200})
    return np.asarray(r.x)
