"""The uncertainty budget in every report: summary.json's ``uncertainty_budget``, the table on
index.html and ``pivotd results --budget SEQ``, from a real bound with its budget
(pivotd/calibration/budget.py on a synthetic pose set with a configured robot scale)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pivotd.calibration.budget import TypeBInputs
from pivotd.calibration.tcp import solve_tcp
from pivotd.calibration.uncertainty import estimate_with_uncertainty
from pivotd.cli import main
from pivotd.daemon.persistence import ResultStore
from pivotd.daemon.report_budget import budget_of, format_budget
from pivotd.daemon.report_html import render_index
from pivotd.daemon.reports import write_report
from pivotd.joints import Joints
from pivotd.kinematics import IDEAL_GEOMETRY, forward

TCP = np.array([0.23, -0.17, -120.62])
PLAN = [(0.0, 0.0), (-125.0, 0.0), (-30.0, 45.0), (-112.0, 45.0), (60.0, 45.0),
        (150.0, 45.0), (10.0, 22.0), (-170.0, 30.0)]


def uncertainty_record() -> dict:
    rng = np.random.default_rng(12)
    poses, joints = [], []
    for az, tilt in PLAN:
        T = forward(Joints(0.0, 0.0, 0.0, az, tilt))
        T[:3, 3] = -T[:3, :3] @ TCP + rng.normal(0.0, 0.002, 3)
        poses.append(T)
        joints.append(Joints(*(float(v) for v in T[:3, 3]), az, tilt))
    P, r = np.stack(poses), np.zeros((len(PLAN), 3))
    sol = solve_tcp(P, r)
    _, u = estimate_with_uncertainty(
        sol, P, r, joints, IDEAL_GEOMETRY, systematic_u95_mm=0.002,
        type_b=TypeBInputs(robot_linear_scale_ppm=(100.0, 100.0, 100.0)))
    assert u is not None
    return {"seq": 7, "code": 0, "job": "pivot-calibration", "job_id": 1, "tool_id": 1,
            "time": 1797271873, "message": "ok", "tcp_mm": [float(v) for v in sol.tcp_mm],
            "tcp_u95_mm": u.u95_mm, "tcp_sigma_mm": list(u.sigma_mm),
            "details": {"uncertainty": u.to_json_dict()}}


def test_budget_table_adds_up_to_the_bound() -> None:
    record = uncertainty_record()
    table = budget_of(record)
    assert table is not None
    assert table["tcp_u95_um"] == pytest.approx(record["tcp_u95_mm"] * 1e3, abs=1e-3)
    random = np.sqrt(table["statistical_u95_um"] ** 2 + table["systematic_u95_um"] ** 2
                     + table["type_b_u95_um"] ** 2)
    assert random + table["linear_u95_um"] == pytest.approx(table["tcp_u95_um"], abs=1e-3)
    terms = {r["term"]: r for r in table["rows"]}
    assert terms["vision systematic (validated)"]["u95_um"] == pytest.approx(2.0)
    assert terms["robot linear scale x"]["u95_um"] > 1.0 and not \
        terms["robot linear scale x"]["assumed"]
    assert terms["robot tilt zero"]["assumed"] and terms["robot tilt zero"]["u95_um"] == 0.0
    assert "robot_tilt_zero_deg" in table["assumptions"]
    assert "robot_linear_scale_ppm" not in table["assumptions"]
    # a record without a bound (verify, an old record) has no budget
    assert budget_of({"details": {"max_offset_mm": 0.01}}) is None
    assert budget_of({"job": "verify"}) is None


def test_summary_json_and_index_html_carry_the_budget(tmp_path: Path) -> None:
    record = uncertainty_record()
    folder = write_report(tmp_path, record)
    summary = json.loads((folder / "summary.json").read_text())
    table = summary["uncertainty_budget"]
    assert table == budget_of(record)
    page = (folder / "index.html").read_text()
    assert page == render_index(summary)
    assert "<h2>Uncertainty budget</h2>" in page
    assert "robot linear scale x" in page and "calibration.uncertainty.budget" in page
    assert f"{table['tcp_u95_um']:.6g} um" in page
    assert "the bound assumes" not in page and "bound assumes robot and camera exact" in page
    # the budget is its own section, not repeated under "Other fields"
    assert "uncertainty_budget" not in page


def test_results_budget_prints_the_table(tmp_path: Path, capsys) -> None:
    store = ResultStore(tmp_path)
    record = uncertainty_record()
    store.append(record)
    store.append({"seq": 8, "code": 0, "job": "verify", "tool_id": 1, "time": 1797271900})
    assert main(["results", "--state-dir", str(tmp_path), "--budget", "7"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("uncertainty budget of record 7 (pivot-calibration, tool 1, code 0")
    assert out.splitlines()[1].split()[:4] == ["term", "kind", "input", "u95"]
    assert "robot linear scale y" in out and "u = 100 ppm" in out
    table = budget_of(record)
    assert f"95 % bound: {table['tcp_u95_um']:.2f} um" in out
    assert table["assumptions"] in out
    assert out.strip() == format_budget(table, out.splitlines()[0]).strip()
    assert main(["results", "--state-dir", str(tmp_path), "--budget", "7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["uncertainty_budget"] == table
    # a record without a bound: said, exit 1; no such record: one line, exit 2
    assert main(["results", "--state-dir", str(tmp_path), "--budget", "8"]) == 1
    assert "has no uncertainty budget" in capsys.readouterr().out
    assert main(["results", "--state-dir", str(tmp_path), "--budget", "99"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--budget 99: no record with seq 99" in err[0]
