"""Report retention: limits by count, age, size and free space; what is never deleted; disk low
on the PLC bit, the status page and /metrics; the pin command; the reports config keys."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pivotd.cli import main
from pivotd.config import ReportKeep, ReportsConfig, config_from_mapping
from pivotd.daemon.reports import report_folder_name, write_report
from pivotd.daemon.retention import (
    PIN_FILE,
    DiskUsage,
    ReportRetention,
    find_report_of_seq,
    is_pinned,
    pin,
)
from pivotd.errors import ConfigError
from pivotd.plc import registers as reg

T0 = 1_797_033_600.0  # 2026-12-12 00:00 UTC
MB = 1_000_000


def make_folder(base: Path, *, tool: int, ok: bool, t: float, size: int = 1000, seq: int = 1,
                job: str = "pivot-calibration") -> str:
    name = report_folder_name(t, job, tool)
    folder = base / name
    n = 2
    while folder.exists():
        folder = base / f"{name}-{n}"
        n += 1
    folder.mkdir(parents=True)
    summary = {"report": folder.name, "seq": seq, "tool_id": tool, "code": 0 if ok else 403,
               "time": t, "job": job}
    (folder / "summary.json").write_text(json.dumps(summary))
    (folder / "pose01_x.png").write_bytes(b"\0" * size)
    return folder.name


class FakeDisk:
    """A volume of ``capacity`` bytes holding the report folders and ``other`` bytes."""

    def __init__(self, base: Path, capacity: int, other: int = 0) -> None:
        self.base, self.capacity, self.other = base, capacity, other

    def __call__(self, path: str) -> DiskUsage:
        used = self.other + sum(f.stat().st_size for f in self.base.rglob("*") if f.is_file())
        return DiskUsage(self.capacity, used, max(0, self.capacity - used))


def config(count: int | None = None, age_days: float | None = None,
           total_mb: float | None = None, min_free_mb: float = 0.0) -> ReportsConfig:
    return ReportsConfig(keep=ReportKeep(count=count, age_days=age_days, total_mb=total_mb),
                         min_free_mb=min_free_mb)


def test_count_limit_deletes_oldest_first_and_keeps_newest_good_and_failed_per_tool(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    base = tmp_path / "reports"
    failed_1 = make_folder(base, tool=1, ok=False, t=T0)            # tool 1's newest failure
    old_ok = [make_folder(base, tool=1, ok=True, t=T0 + 60 * i) for i in range(1, 6)]
    only_2 = make_folder(base, tool=2, ok=True, t=T0 + 30)          # tool 2's only report
    pinned = make_folder(base, tool=1, ok=True, t=T0 + 10)
    pin(base / pinned)
    retention = ReportRetention(base, config(count=4), clock=lambda: T0 + 3600)
    retention.scan()
    caplog.set_level(logging.INFO, logger="pivotd.retention")
    deleted = retention.prune()
    # 8 folders, limit 4: the 4 oldest deletable ones go (not the failure, the pinned one,
    # tool 2's only one, nor tool 1's newest success)
    assert [d.name for d in deleted] == old_ok[:4]
    assert sorted(p.name for p in base.iterdir()) == sorted(
        [failed_1, pinned, only_2, old_ok[4]])
    assert all(d.reason == f"{n} reports, more than reports.keep.count 4"
               for d, n in zip(deleted, (8, 7, 6, 5), strict=True))
    lines = [r.getMessage() for r in caplog.records if "deleted" in r.getMessage()]
    assert len(lines) == 4 and all(name in line for name, line in zip(old_ok, lines,
                                                                          strict=False))
    # nothing more to delete: a second prune deletes nothing and logs nothing
    caplog.clear()
    assert retention.prune() == [] and not caplog.records
    assert retention.status()["deleted_total"] == 4


def test_age_and_size_limits(tmp_path: Path) -> None:
    base = tmp_path / "reports"
    names = [make_folder(base, tool=1, ok=True, t=T0 + 86400 * i, size=100_000)
             for i in range(10)]
    retention = ReportRetention(base, config(age_days=5.5), clock=lambda: T0 + 86400 * 10)
    retention.scan()
    deleted = retention.prune()
    # ages 10..1 days: those older than 5.5 days (10, 9, 8, 7, 6) go
    assert [d.name for d in deleted] == names[:5]
    assert deleted[0].reason == "10.0 days old, older than reports.keep.age_days 5.5"
    retention.config = config(total_mb=0.25)
    deleted = retention.prune()
    # 5 x ~0.1 MB: two left keep the total <= 0.25 MB
    assert [d.name for d in deleted] == names[5:8]
    assert retention.total_bytes <= 0.25 * MB and retention.count == 2


def test_free_space_floor_prunes_before_writing_then_reports_disk_low(tmp_path: Path) -> None:
    base = tmp_path / "reports"
    names = [make_folder(base, tool=1, ok=True, t=T0 + i, size=300_000) for i in range(4)]
    disk = FakeDisk(base, capacity=2_000_000, other=500_000)  # free 0.3 MB
    retention = ReportRetention(base, config(min_free_mb=0.8), clock=lambda: T0 + 10,
                                disk_usage=disk)
    retention.scan()
    assert retention.disk_low
    assert retention.before_write()  # two folders deleted: free 0.9 MB >= 0.8 MB
    assert sorted(p.name for p in base.iterdir()) == names[2:]
    assert not retention.disk_low and retention.free_bytes == disk("").free > 800_000
    disk.other = 1_500_000  # someone else fills the disk: only the protected one is left
    assert not retention.before_write()
    assert retention.disk_low and [p.name for p in base.iterdir()] == [names[3]]
    status = retention.status()
    assert status["disk_low"] is True and status["min_free_bytes"] == 800_000
    assert status["last_deleted"]["reason"].endswith("below reports.min_free_mb 0.8")


@st.composite
def folder_sets(draw: st.DrawFn) -> tuple[list[dict], ReportsConfig, int]:
    n = draw(st.integers(0, 14))
    folders = [dict(tool=draw(st.integers(1, 3)), ok=draw(st.booleans()),
                    age_s=draw(st.integers(0, 20)) * 3600.0,
                    size=draw(st.integers(1, 40)) * 1000, pinned=draw(st.booleans()))
               for _ in range(n)]
    limits = config(count=draw(st.none() | st.integers(1, 10)),
                    age_days=draw(st.none() | st.sampled_from([0.1, 0.3, 0.6])),
                    total_mb=draw(st.none() | st.sampled_from([0.05, 0.1, 0.2])),
                    min_free_mb=draw(st.sampled_from([0.0, 0.1, 0.3])))
    capacity = draw(st.sampled_from([300_000, 600_000, 2_000_000]))
    return folders, limits, capacity


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=folder_sets())
def test_retention_properties_against_an_oracle(tmp_path_factory: pytest.TempPathFactory,
                                                case: tuple[list[dict], ReportsConfig, int]
                                                ) -> None:
    """Whatever the folders and limits: the newest good and failed of each tool and every
    pinned one survive; every deleted folder is older than every deletable survivor; each
    deletion was needed (putting the newest deleted one back breaks a limit); and when a
    deletable folder survives, every limit holds."""
    folders, limits, capacity = case
    base = tmp_path_factory.mktemp("r") / "reports"
    base.mkdir()
    now = T0 + 10 * 86400
    made = []
    for f in folders:
        name = make_folder(base, tool=f["tool"], ok=f["ok"], t=now - f["age_s"], size=f["size"])
        if f["pinned"]:
            pin(base / name)
        made.append({**f, "name": name, "time": now - f["age_s"],
                     "bytes": (base / name / "summary.json").stat().st_size + f["size"]
                     + ((base / name / PIN_FILE).stat().st_size if f["pinned"] else 0)})
    disk = FakeDisk(base, capacity)
    retention = ReportRetention(base, limits, clock=lambda: now, disk_usage=disk)
    retention.scan()
    retention.prune()
    left = {p.name for p in base.iterdir()}
    # the oracle's own idea of "protected": newest by (time, name) per (tool, ok)
    newest: dict[tuple[int, bool], dict] = {}
    for f in made:
        k = (f["tool"], f["ok"])
        if k not in newest or (f["time"], f["name"]) > (newest[k]["time"], newest[k]["name"]):
            newest[k] = f
    keep = {f["name"] for f in newest.values()} | {f["name"] for f in made if f["pinned"]}
    assert keep <= left
    deletable_left = [f for f in made if f["name"] in left and f["name"] not in keep]
    deleted = [f for f in made if f["name"] not in left]
    order = lambda f: (f["time"], f["name"])  # noqa: E731
    if deleted and deletable_left:
        assert max(map(order, deleted)) < min(map(order, deletable_left))
    kept = [f for f in made if f["name"] in left]
    total = sum(f["bytes"] for f in kept)
    free = capacity - total

    def violated(count: int, total_bytes: int, free_bytes: int, oldest_age_s: float) -> bool:
        k = limits.keep
        return ((k.count is not None and count > k.count)
                or (k.total_mb is not None and total_bytes > k.total_mb * MB)
                or (k.age_days is not None and oldest_age_s > k.age_days * 86400)
                or free_bytes < limits.min_free_mb * MB)

    if deletable_left:
        assert not violated(len(kept), total, free, max(f["age_s"] for f in deletable_left))
    if deleted:
        back = max(deleted, key=order)
        assert violated(len(kept) + 1, total + back["bytes"], free - back["bytes"],
                        back["age_s"])
    assert retention.disk_low == (max(0, free) < limits.min_free_mb * MB)


def test_disk_low_sets_plc_status_bit_11() -> None:
    from pivotd.daemon.core import DaemonCore

    class Store:
        def last_results(self) -> dict:
            return {}

        def append(self, record: dict) -> dict:
            return record

    low = {"now": False}
    core = DaemonCore(lambda job, tool: None, [1], Store(),  # type: ignore[arg-type]
                      disk_low=lambda: low["now"])
    core._poll_health()
    assert not core.status_bits() & (1 << 11)
    low["now"] = True
    core._poll_health()
    assert core.status_bits() & (1 << reg.Bit.DISK_LOW) == 2048
    from pivotd.plc.client import Status

    words = core.image.read(0, 16)
    assert Status.from_words(words).disk_low and not Status.from_words([w if i != 3 else 0
                                                  for i, w in enumerate(words)]).disk_low


def test_status_page_and_metrics_show_disk(tmp_path: Path) -> None:
    from pivotd.web.hub import StatusHub
    from pivotd.web.metrics import Metrics

    base = tmp_path / "reports"
    make_folder(base, tool=1, ok=True, t=T0, size=5000)
    retention = ReportRetention(base, config(min_free_mb=0.5),
                                disk_usage=FakeDisk(base, capacity=100_000))
    retention.scan()

    class Core:
        state = 4
        error_code = 0
        image = reg.RegisterImage()
        job = None

    hub = StatusHub(Core(), object(), [], report_dir=base, storage=retention)
    disk = hub.snapshot()["disk"]
    assert disk["disk_low"] is True and disk["reports"] == 1
    assert disk["free_bytes"] == 100_000 - retention.total_bytes
    body = Metrics(hub).generate().decode()
    assert "pivotd_disk_low 1.0" in body and "pivotd_reports 1.0" in body
    assert f"pivotd_disk_free_bytes {float(disk['free_bytes'])}" in body


def test_report_without_pictures_and_same_frame_once(tmp_path: Path) -> None:
    from pivotd.procedure.overlay import OverlayImage

    crop = np.full((80, 120), 200, np.uint8)
    crop[20:60, 30:70] = 20
    same = OverlayImage(crop, (10.0, 20.0), 1.0, "a")
    other = OverlayImage(np.roll(crop, 5, axis=1), (10.0, 20.0), 1.0, "b")
    record = {"job": "pivot-calibration", "tool_id": 1, "time": T0, "code": 0, "seq": 3}
    folder = write_report(tmp_path, record, images={"pose01_x": same, "pose02_x": same,
                                                   "pose03_x": other})
    summary = json.loads((folder / "summary.json").read_text())
    pngs = sorted(p.name for p in folder.glob("pose*.png"))
    assert pngs == ["pose01_x.png", "pose03_x.png"]
    assert summary["same_frame"] == {"pose02_x": "pose01_x.png"}
    bare = write_report(tmp_path, record, images={"pose01_x": same}, pictures=False,
                        plot=False, omitted="reports.images is none")
    assert sorted(p.name for p in bare.iterdir()) == ["index.html", "summary.json"]
    assert json.loads((bare / "summary.json").read_text())["pictures_omitted"] == \
        "reports.images is none"


def test_pin_and_unpin_from_the_results_command(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    base = tmp_path / "reports"
    make_folder(base, tool=1, ok=True, t=T0, seq=7)
    newer = make_folder(base, tool=1, ok=True, t=T0 + 100, seq=7)  # seq wrapped: newest wins
    assert find_report_of_seq(base, 7) == base / newer
    assert main(["results", "--state-dir", str(tmp_path), "--pin", "7"]) == 0
    assert is_pinned(base / newer) and "pinned" in capsys.readouterr().out
    assert main(["results", "--state-dir", str(tmp_path), "--unpin", "7"]) == 0
    assert not is_pinned(base / newer)
    assert main(["results", "--state-dir", str(tmp_path), "--pin", "8"]) == 2
    assert "seq 8: no report" in capsys.readouterr().err


@pytest.mark.parametrize(("reports", "message"), [
    ({"images": "some"}, "reports.images: 'some' is not one of"),
    ({"keep": {"count": 0}}, "reports.keep.count: 0 is below the minimum 1"),
    ({"keep": {"size_mb": 5}}, "reports.keep.size_mb: unknown key"),
    ({"min_free_mb": -1}, "reports.min_free_mb: -1.0 is below the minimum 0.0"),
])
def test_reports_config_errors_name_the_key(tmp_path: Path, reports: dict, message: str) -> None:
    data = {"robot": {"driver": "modbus-tcp", "host": "127.0.0.1"},
            "tools": {1: {"name": "t"}}, "reports": reports}
    with pytest.raises(ConfigError) as exc:
        config_from_mapping(data)
    assert str(exc.value).startswith(message)


def test_reports_config_with_no_limits_is_summarised() -> None:
    cameras = {v: {"driver": "folder", "folder": "/tmp"} for v in ("x", "y")}
    data = {"robot": {"driver": "modbus-tcp", "host": "127.0.0.1"}, "cameras": cameras,
            "tools": {1: {"name": "t"}},
            "reports": {"keep": {"count": None, "age_days": None, "total_mb": 500}}}
    lines = config_from_mapping(data).summary()
    assert "reports: images all, keep 500 MB, free-space floor 1000 MB" in lines
    data["reports"]["keep"]["total_mb"] = None
    assert "reports: images all, keep all, free-space floor 1000 MB" in \
        config_from_mapping(data).summary()


def test_reports_config_defaults_fit_a_small_cell_pc() -> None:
    keep = ReportsConfig().keep
    assert (keep.count, keep.age_days, keep.total_mb) == (1000, 365.0, 2000.0)
    assert ReportsConfig().min_free_mb == 1000.0 and ReportsConfig().images == "all"


def _service(tmp_path: Path, images: str):  # noqa: ANN202
    from types import SimpleNamespace

    from pivotd.config import load_config
    from pivotd.daemon.service import Service

    repo = Path(__file__).resolve().parents[2]
    config = load_config(repo / "config" / "pivotd.yaml",
                         [f"state_dir={tmp_path / 'state'}", f"reports.images={images}",
                          "reports.min_free_mb=0.5",
                          f"sim.scene={repo / 'config' / 'scenes' / 'fast.yaml'}"])
    service = Service(config)
    service.store = SimpleNamespace()
    crop = np.full((60, 60), 200, np.uint8)
    from pivotd.procedure.overlay import OverlayImage

    service._last_job = SimpleNamespace(report_images={
        "pose01_x": OverlayImage(crop, (0.0, 0.0), 1.0, "x"),
        "pose01_y": OverlayImage(crop + 1, (0.0, 0.0), 1.0, "y")})
    return service


@pytest.mark.parametrize(("images", "code", "free", "expect_pictures", "why"), [
    ("all", 202, 10_000_000, True, None),
    ("failed", 202, 10_000_000, True, None),
    ("failed", 0, 10_000_000, False, "reports.images is failed"),
    ("none", 202, 10_000_000, False, "reports.images is none"),
    ("all", 202, 100_000, False, "disk low: 0 MB free, below reports.min_free_mb 0.5"),
])
def test_service_writes_pictures_by_reports_images_and_free_space(
        tmp_path: Path, images: str, code: int, free: int, expect_pictures: bool,
        why: str | None) -> None:
    import asyncio

    service = _service(tmp_path, images)
    reports = service.config.report_dir
    reports.mkdir(parents=True)
    service.retention = ReportRetention(
        reports, service.config.reports,
        disk_usage=lambda path: DiskUsage(10**9, 10**9 - free, free))
    record = {"seq": 4, "code": code, "job": "pivot-calibration", "job_id": 1, "tool_id": 1,
              "time": T0, "message": "failed", "details": {}}
    asyncio.run(service.on_result(record, None))
    (folder,) = service.reports_written
    pngs = sorted(p.name for p in folder.glob("*.png"))
    assert (pngs == ["pose01_x.png", "pose01_y.png"]) == expect_pictures
    summary = json.loads((folder / "summary.json").read_text())
    assert summary.get("pictures_omitted") == why
    assert service.retention.count == 1 and service.retention.disk_low == (free < 500_000)
