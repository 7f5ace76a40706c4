"""Start-up warm-up: what the first job would otherwise do once, while the PLC polls.

A job's first run pays for imports done lazily on first use (scikit-learn's estimators in the
vision, matplotlib's font cache in the report), the pose plan of the configuration (~0.2 s
of scipy) and the uncertainty bound's Monte-Carlo draws (2^17 samples per degree of freedom).
Done in a worker thread they still take the interpreter from the event loop in long pieces
(an import or a C call holds it throughout), so the daemon does them at start-up, before it
tells systemd and the PLC it is ready (pivotd/daemon/service.py); every later job finds them
done (the caches are process-wide).
"""

from __future__ import annotations

import importlib
import logging
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # not imported at run time: the report worker imports this module for
    # warm_report_process, and the procedure's config pulls in the vision and scipy (~30 MB
    # of the report process's memory for nothing)
    from pivotd.kinematics import RobotGeometry
    from pivotd.procedure.config import ProcedureConfig

log = logging.getLogger("pivotd.daemon")

#: modules the vision and the report import on first use (pivotd/vision/methods.py,
#: pivotd/daemon/report_plot.py)
VISION_MODULES = ("sklearn.linear_model", "sklearn.svm")
PLOT_MODULES = ("matplotlib.backends.backend_agg", "matplotlib.figure", "matplotlib.ticker")
LAZY_MODULES = VISION_MODULES + PLOT_MODULES


def _import(names: tuple[str, ...]) -> None:
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as exc:  # an optional dependency a custom setup does without
            log.debug("warm-up: not importing %s: %s", name, exc)


def warm_view_process() -> None:
    """A view worker process's start-up (pivotd.processes): the vision and its lazy
    imports, so the first job's first locate does not pay for them."""
    _import(("pivotd.vision", *VISION_MODULES))


def warm_report_process() -> None:
    """The report worker process's start-up: the report modules, matplotlib and one small
    plot (the font cache)."""
    _import(("pivotd.daemon.reports", "pivotd.daemon.report_html", *PLOT_MODULES))
    try:
        _plot()
    except Exception:  # noqa: BLE001 - the first report draws it and logs a real error
        log.warning("warm-up of the residual plot failed; the first report does it",
                    exc_info=True)


def warm_up(config: ProcedureConfig, geometry: RobotGeometry, plot: bool = True) -> float:
    """Import LAZY_MODULES, plan the pivot calibration of ``config`` in a cell of
    ``geometry``, draw the bound's samples and (``plot``: when the report is drawn in this
    process) render one small residual plot (fonts).
    Blocking, CPU heavy: call it in a thread. Returns the seconds it took. A step that fails
    is logged and skipped: the first job then does it itself, as without the warm-up."""
    started = time.perf_counter()
    _import(LAZY_MODULES if plot else VISION_MODULES)
    steps = (("the pose plan", lambda: _plan(config, geometry)),
             ("the bound's draws", lambda: _draws(config)),
             *((("the residual plot", _plot),) if plot else ()))
    for what, step in steps:
        try:
            step()
        except Exception:  # noqa: BLE001 - the job will do it again and report a real error
            log.warning("warm-up of %s failed; the first job does it", what, exc_info=True)
    return time.perf_counter() - started


def _plan(config: ProcedureConfig, geometry: RobotGeometry) -> None:
    from pivotd.procedure.jobs.pivot import pivot_plan

    pivot_plan(config, geometry)


def _draws(config: ProcedureConfig) -> None:
    from pivotd.calibration.uncertainty import warm_bound_draws

    warm_bound_draws(config.poses)


def _plot() -> None:
    from pivotd.daemon.report_plot import Limit, Panel, draw_panels

    draw_panels([Panel("warm-up", "pose", "distance (um)", ["1", "2"],
                       {"distance": [1.0, 2.0]}, [Limit(3.0, "limit")], positive=True)],
                title="warm-up", width_px=300)
