"""The uncertainty budget of a TCP (GUM): what the residuals cannot show, named and carried
into the 95 % bound. Pure functions, no I/O; mm unless a name says otherwise; flange frame for
the TCP, robot base frame for the poses.

The statistical part of the bound (pivotd/calibration/uncertainty.py) comes from the residuals
of the solve: the vision's noise, the robot's unobserved repeatability, its rotary-axis error.
A pivot calibration cannot see an error that moves every pose consistently with some TCP: such
an error goes into the TCP and leaves no residual. Each such error here is a GUM Type B term
with its input from the config, propagated to the TCP through the estimator actually used
(x = L b, L A = I, the TCP rows L_tcp (3, 3N)): a pose error e (3N, base mm) moves the TCP by
L_tcp e. Three kinds, combined as a calibration certificate combines them:

* standard uncertainties (``quadrature``): an input with standard uncertainty u and pose
  sensitivity e(u) gives the TCP a Gaussian error with covariance g g^T, g = L_tcp e(u);
  all of them together with the statistical part: u95 = sqrt(stat95^2 + sys95^2 + B95^2),
  B95 the 95 % length of the joint Type B covariance (norm_bound_factor, sigma known);
  - robot linear scale per axis k (``robot_linear_scale_ppm``): the true linear stage moves
    (1 + s_k) q_k for a reported q_k, so pose i carries s_k q_ik along base axis k;
    pivoting cannot see it (a TCP scaled with the robot fits every pose): 0.1 % on a 120 mm
    tool is ~120 um of TCP;
  - robot rotary zero offsets (``robot_azimuth_zero_deg``, ``robot_tilt_zero_deg``): the same
    angle error at every pose, J_i delta (J_i the pivot's Jacobian per deg);
  - camera scale (``camera_scale_ppm``) while the camera-to-robot mapping is nominal: the
    measured residuals r_i are off by eps r_i;
* bias limits (``linear``): an error bounded by a known limit b whose sign and size within it
  the images do not show, added to the bound linearly (a bias is not a random error that
  quadrature may average away): the tip's out-of-roundness (per tool ``tip_roundness_mm``,
  TIP_AXIAL_BIAS_PER_ROUNDNESS times it along the tool axis: the bound either holds a
  confident TCP of an out-of-round tip or the gate refuses it);
* a known bias left uncorrected (``linear``): with ``residual_correction`` off the procedure
  ignores the measured residuals; the TCP then differs from the corrected estimate by
  exactly -L_tcp r, which is added to the bound of the corrected estimate linearly (GUM F.2.4.5:
  an uncorrected known bias enlarges the expanded uncertainty by its magnitude).

A term whose input is not given (null, the default) is assumed zero: the bound rests on it,
and :func:`assumptions_line` names it with the key that would carry it (docs/uncertainty.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: the axial TCP bias of an out-of-round tip per mm of out-of-roundness (largest minus
#: smallest radius), as a limit: a tip of radius r (1 + a cos 2 (phi - angle)) (roundness
#: 2 a r) biases the TCP along the tool axis by 0.7-1.0 x its roundness on the simulated
#: default cell and up to 2.5 x on the thesis-like one (r = 0.5 mm, a = 3 %: 76 um; the
#: servo moves of a robot with unobserved error amplify it); the limit covers the largest
#: seen (docs/uncertainty.md)
TIP_AXIAL_BIAS_PER_ROUNDNESS = 3.0

#: budget keys under the daemon config's calibration section
BUDGET_KEY = "calibration.uncertainty.budget"


@dataclass(frozen=True)
class TypeBInputs:
    """The Type B inputs of one job (module docstring); None: not given, assumed zero.

    robot_linear_scale_ppm: standard uncertainty of each linear axis' scale x, y, z (ppm);
    robot_rotary_zero_deg: standard uncertainty of the azimuth and tilt zero (deg), each None
    when not given; camera_scale_ppm: standard uncertainty of the cameras' PPMM (ppm), applies
    when ``mapping_nominal``; tip_roundness_mm: the tool's out-of-roundness (peak-to-valley,
    mm), ``tip_roundness_key`` the tool-table key it comes from; tool_axis: unit vector of the
    tool axis in the flange frame (tip to flange); residual_correction: whether the estimate
    applied the measured residuals; robot_backlash_mm / _deg: the full play of each linear
    (mm) and rotary (deg) axis, and rest_side (N, 5: x, y, z, azimuth, tilt; all poses in
    measurement order): the sign of each axis' last commanded move before the pose (0: not
    moved), the side it rests from.
    """

    robot_linear_scale_ppm: tuple[float, float, float] | None = None
    robot_rotary_zero_deg: tuple[float | None, float | None] = (None, None)
    camera_scale_ppm: float | None = None
    mapping_nominal: bool = True
    tip_roundness_mm: float | None = None
    tip_roundness_key: str = "tools.<id>.tip_roundness_mm"
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    residual_correction: bool = True
    robot_backlash_mm: tuple[float, float, float] | None = None
    robot_backlash_deg: tuple[float, float] | None = None
    rest_side: Any = None  # (N, 5): per pose and axis the sign of its last move


@dataclass(frozen=True)
class BudgetTerm:
    """One line of the budget: ``name``; ``kind`` (Type A: from the residuals; Type B: from
    the config; bias: a limit or a known value, added linearly); ``key`` (the config key that
    sets it, None for Type A); ``value`` (the input with its unit, text); ``u95_mm`` (its own
    95 % contribution to the TCP error: 1.96 |g| for one Type B input, its limit for a bias);
    ``combined``: quadrature or linear; ``assumed``: left at its default, the bound takes it
    as zero."""

    name: str
    kind: str
    key: str | None
    value: str
    u95_mm: float
    combined: str
    assumed: bool = False
    sensitivity_mm: tuple[float, float, float] | None = None

    def to_json_dict(self) -> dict[str, Any]:
        return {"term": self.name, "kind": self.kind, "key": self.key, "value": self.value,
                "u95_um": round(self.u95_mm * 1e3, 4), "combined": self.combined,
                "assumed": self.assumed}


def _stack(per_pose: np.ndarray) -> np.ndarray:
    return np.asarray(per_pose, dtype=float).reshape(-1)


def type_b_terms(L_tcp: np.ndarray, linear_joints_mm: np.ndarray, jacobians: np.ndarray,
                 residuals_mm: np.ndarray, inputs: TypeBInputs
                 ) -> tuple[list[BudgetTerm], np.ndarray, float]:
    """The Type B terms of the estimator with TCP rows ``L_tcp`` (3, 3N) over the N poses
    used: their reported linear joints (N, 3, mm), pivot Jacobians (N, 3, 2, mm per deg) and
    measured residuals (N, 3, base mm). Returns (terms, the joint covariance of the
    standard-uncertainty terms (3, 3, mm^2), the sum of the bias limits (mm))."""
    L = np.asarray(L_tcp, dtype=float)
    q = np.asarray(linear_joints_mm, dtype=float)
    J = np.asarray(jacobians, dtype=float)
    r = np.asarray(residuals_mm, dtype=float)
    n = q.shape[0]
    terms: list[BudgetTerm] = []
    cov = np.zeros((3, 3))
    key = BUDGET_KEY

    def standard(name: str, k: str, value: str, g: np.ndarray | None) -> None:
        nonlocal cov
        if g is None:
            terms.append(BudgetTerm(name, "type B", k, value, 0.0, "quadrature", True))
            return
        cov = cov + np.outer(g, g)
        terms.append(BudgetTerm(name, "type B", k, value, 1.959964 * float(np.linalg.norm(g)),
                                "quadrature", False, tuple(float(v) for v in g)))

    scale = inputs.robot_linear_scale_ppm
    for k, axis in enumerate("xyz"):
        name = f"robot linear scale {axis}"
        if scale is None:
            standard(name, f"{key}.robot_linear_scale_ppm", "not given: assumed exact", None)
            continue
        e = np.zeros((n, 3))
        e[:, k] = q[:, k] * float(scale[k]) * 1e-6
        standard(name, f"{key}.robot_linear_scale_ppm", f"u = {scale[k]:g} ppm",
                 L @ _stack(e))
    for k, (axis, u) in enumerate(zip(("azimuth", "tilt"), inputs.robot_rotary_zero_deg,
                                      strict=True)):
        name = f"robot {axis} zero"
        if u is None:
            standard(name, f"{key}.robot_{axis}_zero_deg", "not given: assumed exact", None)
            continue
        standard(name, f"{key}.robot_{axis}_zero_deg", f"u = {u:g} deg",
                 L @ _stack(J[:, :, k] * float(u)))
    if inputs.mapping_nominal:
        u = inputs.camera_scale_ppm
        if u is None:
            standard("camera scale (nominal mapping)", f"{key}.camera_scale_ppm",
                     "not given: assumed exact", None)
        else:
            standard("camera scale (nominal mapping)", f"{key}.camera_scale_ppm",
                     f"u = {u:g} ppm", L @ _stack(r * float(u) * 1e-6))
    bias = 0.0
    rnd = inputs.tip_roundness_mm
    if rnd is None:
        terms.append(BudgetTerm("tip out-of-roundness", "bias", inputs.tip_roundness_key,
                                "not given: assumed round", 0.0, "linear", True))
    else:
        b = TIP_AXIAL_BIAS_PER_ROUNDNESS * float(rnd)
        bias += b
        axis = np.asarray(inputs.tool_axis, dtype=float)
        terms.append(BudgetTerm("tip out-of-roundness", "bias", inputs.tip_roundness_key,
                                f"{rnd * 1e3:g} um (axial limit {b * 1e3:.1f} um)", b,
                                "linear", False, tuple(float(v) for v in axis * b)))
    return terms, cov, bias


#: the relative standard uncertainty of a backlash correction: a reversal test gives an
#: axis' play to about a quarter, and the play varies along the travel and with the load
BACKLASH_REL_UNCERTAINTY = 0.25


def backlash_offsets_mm(inputs: TypeBInputs, jacobians: np.ndarray) -> np.ndarray | None:
    """(N, 3): the true pivot position minus the reported one at each pose from the axes'
    play, base mm: an axis that last moved in + stops half its play short, one that moved
    in - half its play beyond (true = reported - b/2 sign); the rotary axes' through the
    pivot Jacobians ``jacobians`` (N, 3, 2, mm per deg). None without any play given or
    without the rest sides."""
    if (inputs.robot_backlash_mm is None and inputs.robot_backlash_deg is None) \
            or inputs.rest_side is None:
        return None
    J = np.asarray(jacobians, dtype=float)
    s = np.asarray(inputs.rest_side, dtype=float)
    if s.shape != (J.shape[0], 5):
        return None
    out = np.zeros((J.shape[0], 3))
    if inputs.robot_backlash_mm is not None:
        out += -0.5 * np.asarray(inputs.robot_backlash_mm, dtype=float)[None, :] * s[:, :3]
    if inputs.robot_backlash_deg is not None:
        rot = -0.5 * np.asarray(inputs.robot_backlash_deg, dtype=float)[None, :] * s[:, 3:]
        out += np.einsum("nik,nk->ni", J, rot)
    return out


def backlash_terms(L_tcp: np.ndarray, offsets_mm: np.ndarray | None,
                   inputs: TypeBInputs) -> tuple[list[BudgetTerm], np.ndarray]:
    """The budget rows of the backlash: the correction's remaining uncertainty
    (BACKLASH_REL_UNCERTAINTY of its effect on the TCP) where a play is given, an assumed row
    for each play not given; and the covariance (3, 3, mm^2)."""
    rows: list[BudgetTerm] = []
    for unit, given in (("mm", inputs.robot_backlash_mm), ("deg", inputs.robot_backlash_deg)):
        if given is None:
            rows.append(BudgetTerm(f"robot backlash ({'linear' if unit == 'mm' else 'rotary'})",
                                   "type B", f"{BUDGET_KEY}.robot_backlash_{unit}",
                                   "not given: assumed none", 0.0, "quadrature", True))
    if offsets_mm is None:
        return rows, np.zeros((3, 3))
    effect = np.asarray(L_tcp, dtype=float) @ _stack(offsets_mm)
    g = BACKLASH_REL_UNCERTAINTY * effect
    b = inputs.robot_backlash_mm or (0.0, 0.0, 0.0)
    rot = inputs.robot_backlash_deg or (0.0, 0.0)
    key = f"{BUDGET_KEY}.robot_backlash_{'mm' if inputs.robot_backlash_mm is not None else 'deg'}"
    rows.insert(0, BudgetTerm(
        "robot backlash (corrected)", "type B", key,
        f"play {', '.join(f'{v * 1e3:g}' for v in b)} um, {', '.join(f'{v:g}' for v in rot)} "
        f"deg, correction {np.linalg.norm(effect) * 1e3:.2f} um, u "
        f"{BACKLASH_REL_UNCERTAINTY:.0%}", 1.959964 * float(np.linalg.norm(g)), "quadrature",
        False, tuple(float(v) for v in g)))
    return rows, np.outer(g, g)


def uncorrected_residual_shift_mm(L_tcp: np.ndarray, residuals_mm: np.ndarray) -> np.ndarray:
    """(3,): the TCP of the uncorrected poses minus that of the residual-corrected ones with
    the same estimator: -L_tcp r (b = -t stacked; correcting the pose by r adds r to b)."""
    return -np.asarray(L_tcp, dtype=float) @ _stack(residuals_mm)


def assumptions_line(terms: list[BudgetTerm] | tuple[BudgetTerm, ...]) -> str:
    """One line naming what the bound takes as exact because its input was not given, with
    the key that would carry each; '' when every term is given."""
    budget: list[str] = []
    other: list[str] = []
    for t in terms:
        if not t.assumed or not t.key:
            continue
        if t.key.startswith(BUDGET_KEY + "."):
            name = t.key[len(BUDGET_KEY) + 1:]
            if name not in budget:
                budget.append(name)
        elif t.key not in other:
            other.append(t.key)
    parts = []
    if budget:
        parts.append(f"robot and camera exact (not given in {BUDGET_KEY}: "
                     f"{', '.join(budget)})")
    if other:
        parts.append(f"tip round (not given: {', '.join(other)})")
    return ("bound assumes " + "; ".join(parts)) if parts else ""
