"""Benchmark: what the status page, /metrics and MQTT cost the daemon's event loop.

The PLC server answers on the same event loop as the status page, so every request the page
or Prometheus makes blocks PLC answers for as long as its handler runs there. Measured here
in process, per call (median and max over N calls), with a large history (4 tools x 2000
records, the most the hub keeps):

- ``snapshot``: the status snapshot (every SSE ``status`` event, /api/status, MQTT state);
- ``snapshot+json``: the same, serialised (what /api/status and an SSE event write);
- ``metrics``: the /metrics body (prometheus-client text format);
- ``results``: /api/results for one tool (2000 records, serialised);
- ``overlay png``: drawing one overlay and encoding it as PNG (runs in its own process,
  not on the loop: shown for what one live image costs the machine).

Baseline in the same run: the PLC server's 5 ms p99 target (plc_load.py); the ratio
handler time / 5 ms says how much of a PLC answer's budget one page request can take.

Run: .venv/bin/python benchmarks/web_cost.py [--calls 200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from plc_load import TARGET_P99_S  # noqa: E402

from pivotd.procedure.overlay import OverlayImage  # noqa: E402
from pivotd.web.hub import StatusHub  # noqa: E402
from pivotd.web.metrics import Metrics  # noqa: E402
from pivotd.web.server import _render_png, dumps  # noqa: E402
from tests.web.web_support import StubCore, StubDevices, record  # noqa: E402


def _time(fn, calls: int) -> tuple[float, float]:  # noqa: ANN001
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, max(times) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    history = []
    t = 1_800_000_000.0
    for i in range(8000):
        tool = 1 + i % 4
        job = 1 if i % 3 else 2
        tcp = [0.2 + rng.normal(0, 0.001), -0.1 + rng.normal(0, 0.001), -120.5]
        history.append(record(tool, job, 0 if i % 17 else 404, tcp, t + i * 60,
                              tcp_sigma_mm=[0.001, 0.001, 0.002], tcp_u95_mm=0.006))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        hub = StatusHub(StubCore((1, 2, 3, 4)), StubDevices(), history, report_dir=Path(tmp),
                        cell="bench", version="0", config_hash="0")
        metrics = Metrics(hub)
        image = rng.integers(0, 255, (560, 560), dtype=np.uint8)
        angles = np.linspace(0, np.pi, 600)
        contour = np.c_[280 + 200 * np.cos(angles), 280 + 200 * np.sin(angles)]
        overlay = OverlayImage(image, title="bench", contour_px=contour,
                               circle_px=(280.0, 280.0, 200.0), bottom_px=(280.0, 480.0),
                               reference_px=(281.0, 279.0, 200.0),
                               reference_bottom_px=(281.0, 479.0))
        cases = {
            "snapshot": hub.snapshot,
            "snapshot+json": lambda: dumps(hub.snapshot()),
            "metrics": metrics.generate,
            "results, first (2000)": lambda: (hub._results_json.clear(), hub.results_json(1)),
            "results, cached": lambda: hub.results_json(1),
            "overlay png (own process)": lambda: _render_png(overlay),
        }
        print(f"event-loop time per call, {args.calls} calls each; history 4 tools x 2000 "
              f"records; baseline: the PLC p99 target {TARGET_P99_S * 1e3:.0f} ms")
        for name, fn in cases.items():
            calls = args.calls if "png" not in name else max(10, args.calls // 10)
            median, worst = _time(fn, calls)
            print(f"  {name:26s} median {median:7.3f} ms  max {worst:7.3f} ms  "
                  f"ratio median/target {median / (TARGET_P99_S * 1e3):.3f}")
        size = len(metrics.generate())
        print(f"  /metrics body {size} bytes; snapshot {len(dumps(hub.snapshot()))} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
