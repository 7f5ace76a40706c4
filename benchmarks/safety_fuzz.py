"""Safety fuzz benchmark: many random sequences on the in-process cell, judged by the oracle.

    .venv/bin/python benchmarks/safety_fuzz.py [--sequences 10000] [--steps 8] [--seed 1]
                                               [--workers 2] [--json]

Each sequence (tests/safety/harness.py): the daemon's core and the real jobs and motion
guard on the simulated cell, a nominal TCP off the truth (within 2 mm, or within 15 mm for a
quarter of the sequences: a wrong tool), then ``--steps`` random steps: PLC commands (Start
of any of the 4 jobs - after Clear / Reset as the state needs, as a PLC program would - or any
single command: Start, Stop, Abort, Hold, Unhold, Reset, Clear) and a random wait, robot
faults from the scene's catalogue (stall, fault and e-stop mid-move, frozen controller
heartbeat, NaN reported joints, e-stop / fault now), link drops, lying vision (sign flips,
x100, NaN, junk, blank frames), camera timeouts and blank frames, SIGHUP reloads.

Half the sequences have a tool table of 4 tools (lengths 40-200 mm, tip radii 0.2-2 mm) in a
tall cell, one of them mounted and the PLC naming any (every (mounted, named) pair comes up);
CLIs of two hosts (no lock file shared) race the daemon and each other with guarded manual
moves (the controller's ownership lease between them). The guard's contract is a mounted tool
of the table (its TCP within ``safety.tool_check.max_tip_error_mm`` of the entry): a job checks
that with images before it moves near the cameras, a CLI cannot; so a CLI's moves in a
sequence whose tool is outside the table (the "wrong tool" quarter without a table) are
judged and counted apart, not as unsafe.

Prints how many sequences ran, how many moves the oracle checked, the unsafe count, the
count of motion more than 0.2 s (simulated) after a stop event, the moves of a wrong tool
below the standoff and the moves executed from a start their guard never checked; exit
status 1 if any is not 0. The sequences run in ``--workers`` processes (seeds seed, seed+1, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def run_one(seed: int, steps: int) -> dict[str, Any]:
    """One sequence; returns its counts (and the failure text, if any)."""
    from pivotd.procedure.tool_table import ToolGeometry
    from tests.safety.harness import (
        CAMERA_MODES,
        COMMANDS,
        CONFIG_VARIANTS,
        ROBOT_FAULTS,
        VISION_MODES,
        Harness,
    )

    rng = np.random.default_rng(seed)
    table: tuple[ToolGeometry, ...] = ()
    if rng.random() < 0.5:
        # the mounted-tool dimension: a table of 4 tools (40-200 mm, 10 mm apart at least;
        # tip radii 0.2-2 mm), any one mounted (0.5 mm off its entry), the PLC naming any
        lengths = rng.choice(np.arange(40, 201, 10), 4, replace=False)
        radii = rng.choice([0.2, 0.5, 1.0, 2.0], 4)
        table = tuple(ToolGeometry(i + 1, (0.0, 0.0, -float(n)), float(r))
                      for i, (n, r) in enumerate(zip(lengths, radii, strict=True)))
        error = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 3))
        h = Harness(seed, error, table=table,  # type: ignore[arg-type]
                    mounted=int(rng.integers(1, 5)))
    else:
        spread = 15.0 if rng.random() < 0.25 else 2.0
        error = tuple(float(v) for v in rng.uniform(-spread, spread, 3))
        h = Harness(seed, error)  # type: ignore[arg-type]
    out: dict[str, Any] = {"seed": seed, "moves": 0, "unsafe": 0, "late": 0, "failure": "",
                           "table": bool(table), "wrong_tool_jobs": 0, "below_standoff": 0,
                           "unchecked_starts": 0, "cli_moves": 0, "cli_refused": 0,
                           "outside_contract": 0, "cli_moves_untabled_tool": 0}
    try:
        for _ in range(steps):
            r = rng.random()
            if r < 0.30:
                named = int(rng.integers(1, 5)) if table else 1
                out["wrong_tool_jobs"] += int(bool(table) and named != h.mounted)
                h.start_job(int(rng.integers(1, 5)), named)
                h.wait(int(rng.integers(0, 375)))
            elif r < 0.36:
                # two masters racing: a CLI of one of two hosts (no shared lock file)
                h.cli_move(int(rng.integers(0, 2)), float(rng.uniform(-20.0, 20.0)))
                h.wait(int(rng.integers(0, 100)))
            elif r < 0.55:
                h.command(COMMANDS[rng.integers(len(COMMANDS))], int(rng.integers(1, 5)))
                h.wait(int(rng.integers(0, 100)))
            elif r < 0.70:
                kinds = (*ROBOT_FAULTS, "estop_now", "fault_now", "clear")
                h.robot_fault(kinds[rng.integers(len(kinds))])
                h.wait(int(rng.integers(0, 50)))
            elif r < 0.78:
                h.drop_link(int(rng.integers(1, 75)))
                h.wait(int(rng.integers(0, 75)))
            elif r < 0.93:
                h.vision(VISION_MODES[rng.integers(len(VISION_MODES))])
                h.camera(CAMERA_MODES[rng.integers(len(CAMERA_MODES))])
            else:
                h.sighup(int(rng.integers(len(CONFIG_VARIANTS))))
            h.check()
        h.wait(100)  # let the last job run on a while
        counts = h.check()
        out.update({k: v for k, v in counts.items() if k in out})
    except AssertionError as exc:
        out["failure"] = str(exc)
        log = h.cell.controller.move_log
        verdicts = h.oracle.judge_log(log)
        beyond = [not h.tool_in_table and r.token in h.cli_tokens for r in log]
        out["moves"] = len(log)
        out["unsafe"] = sum(not v.safe and not b for v, b in zip(verdicts, beyond, strict=True))
        out["outside_contract"] = sum(not v.safe and b
                                      for v, b in zip(verdicts, beyond, strict=True))
        out["late"] = 0 if out["unsafe"] else 1
    finally:
        h.close()
    if not h.tool_in_table:
        out["cli_moves_untabled_tool"] = h.cli["moves"]
    return out


def _batch(args: tuple[int, int, int]) -> list[dict[str, Any]]:
    start, count, steps = args
    import logging

    logging.disable(logging.CRITICAL)  # a fuzz makes every error on purpose
    return [run_one(seed, steps) for seed in range(start, start + count)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=10000)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    started = time.perf_counter()
    chunk = 50
    jobs = [(args.seed + i, min(chunk, args.sequences - i), args.steps)
            for i in range(0, args.sequences, chunk)]
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for batch in pool.map(_batch, jobs):
            results.extend(batch)
            if not args.json and len(results) % 500 < chunk:
                print(f"  {len(results)} sequences, {sum(r['moves'] for r in results)} moves "
                      f"checked, {sum(r['unsafe'] for r in results)} unsafe, "
                      f"{sum(r['late'] for r in results)} with late motion, "
                      f"{sum(1 for r in results if r['failure'])} failed sequences; "
                      f"{time.perf_counter() - started:.0f} s", flush=True)
    wall = time.perf_counter() - started
    failures = [r for r in results if r["failure"]]
    summary = {
        "sequences": len(results),
        "moves_checked": sum(r["moves"] for r in results),
        "unsafe_moves": sum(r["unsafe"] for r in results),
        "late_motion": sum(r["late"] for r in results),
        "sequences_with_moves": sum(1 for r in results if r["moves"]),
        "tool_table_sequences": sum(1 for r in results if r["table"]),
        "wrong_tool_jobs_started": sum(r["wrong_tool_jobs"] for r in results),
        "wrong_tool_below_standoff": sum(r["below_standoff"] for r in results),
        "moves_from_unchecked_starts": sum(r["unchecked_starts"] for r in results),
        "cli_moves": sum(r["cli_moves"] for r in results),
        "cli_refused": sum(r["cli_refused"] for r in results),
        "cli_moves_untabled_tool": sum(r["cli_moves_untabled_tool"] for r in results),
        "cli_outside_contract_unsafe": sum(r["outside_contract"] for r in results),
        "wall_s": round(wall, 1),
        "failures": failures[:5],
    }
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"safety fuzz: {summary['sequences']} sequences "
              f"({summary['sequences_with_moves']} with moves), "
              f"{summary['moves_checked']} moves checked by the oracle, "
              f"{summary['unsafe_moves']} unsafe, {summary['late_motion']} with motion "
              f"> 0.2 s after a stop event; {wall:.0f} s")
        print(f"  tool tables: {summary['tool_table_sequences']} sequences, "
              f"{summary['wrong_tool_jobs_started']} wrong-tool Starts, "
              f"{summary['wrong_tool_below_standoff']} moves of a wrong tool below the "
              f"standoff; two masters: {summary['cli_moves']} CLI moves run, "
              f"{summary['cli_refused']} refused, {summary['moves_from_unchecked_starts']} "
              "moves from a start their guard never checked")
        print(f"  outside the guard's contract (a CLI move of a tool not in the table, "
              f"more than tool_check.max_tip_error_mm off every entry: no images to tell): "
              f"{summary['cli_moves_untabled_tool']} CLI moves, "
              f"{summary['cli_outside_contract_unsafe']} of them left the keep-in or hit a "
              "keep-out (counted apart, not as unsafe)")
        for f in failures[:5]:
            print(f"  seed {f['seed']}: {f['failure'][:300]}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
