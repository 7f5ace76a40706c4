"""Headless Debian Chromium (selenium) watches a real simulated calibration on the page.

The daemon runs the real jobs on the fast simulated cell; the PLC side (pymodbus) sends Reset
and Start. The page is loaded once: the state text must go Idle -> Execute -> Complete through
server-sent events alone (a marker set in the page survives: no reload), the image pair and
the result must appear, and the TCP shown must be the daemon's. Screenshots go to the test's
tmp dir (and to docs/images/ with PIVOTD_UPDATE_SCREENSHOTS=1).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from tests.daemon_service.daemon_proc import Daemon
from tests.web.web_support import REPO, get_json, page_url, require_binary, wait_for

pytestmark = pytest.mark.slow

CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--window-size=1280,1700")

#: records every value the state text takes, and whether the document was reloaded
WATCH_STATE = """
window.__pivotdMarker = 'loaded-once';
window.__states = [document.getElementById('state').textContent];
new MutationObserver(() => {
  const t = document.getElementById('state').textContent;
  if (window.__states[window.__states.length - 1] !== t) window.__states.push(t);
}).observe(document.getElementById('state'), {childList: true, characterData: true,
                                              subtree: true});
"""


def _driver(tmp_path: Path):  # noqa: ANN202 - selenium's WebDriver
    chromium = require_binary("chromium", "chromium-browser")
    chromedriver = require_binary("chromedriver")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_OFFLINE", "true")  # selenium-manager: never download anything
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    options.add_argument(f"--user-data-dir={profile}")
    return webdriver.Chrome(service=Service(chromedriver), options=options)


def test_page_follows_a_calibration_live(tmp_path: Path) -> None:
    driver = _driver(tmp_path)
    daemon = Daemon(tmp_path, fake_jobs=False, extra=["--set", "http.port=0",
                                                      "--set", "cell.name=test-cell-1"])
    try:
        daemon.wait_ready(timeout=60)
        url = page_url(daemon.messages[-1] if "page" in daemon.messages[-1]
                       else next(m for m in daemon.messages if "page http" in m))
        daemon.command(1, 1)  # Reset
        daemon.wait_state(4)  # Idle
        driver.get(url)
        wait_for(lambda: driver.find_element("id", "state").text == "Idle", 15, "Idle shown")
        assert driver.find_element("id", "cell").text == "test-cell-1"
        wait_for(lambda: driver.find_element("id", "link").text == "live", 15, "SSE open")
        driver.execute_script(WATCH_STATE)

        daemon.command(2, 2, job=1, tool=1)  # Start pivot calibration, tool 1
        wait_for(lambda: driver.find_element("id", "state").text == "Execute", 20,
                 "Execute shown")
        wait_for(lambda: driver.find_element("id", "job-pose").text != "-", 30,
                 "a pose shown during the job")
        wait_for(lambda: driver.execute_script(
            "return document.getElementById('img-x').naturalWidth"), 30,
            "the live overlay image")
        driver.save_screenshot(str(tmp_path / "status-page-execute.png"))
        wait_for(lambda: driver.find_element("id", "state").text == "Complete", 90,
                 "Complete shown")
        assert daemon.read(2)[0] == 17  # the PLC agrees

        states = driver.execute_script("return window.__states")
        assert driver.execute_script("return window.__pivotdMarker") == "loaded-once"
        assert states[0] == "Idle" and states[-1] == "Complete", states
        assert states.index("Idle") < states.index("Execute") < states.index("Complete")
        active = driver.find_elements("css selector", "#state-diagram .st.active")
        assert [e.get_attribute("id") for e in active] == ["st-Complete"]

        # the result row and its TCP: the daemon's, near the scene's true TCP
        status = get_json(url + "api/status")
        last = status["tools"][0]["last"]
        assert last["code"] == 0 and last["report"]
        tcp = last["tcp_mm"]
        assert max(abs(a - b) for a, b in zip(tcp, (0.23, -0.17, -120.62), strict=True)) < 0.01
        row = wait_for(lambda: driver.find_element("id", "result-tool-1").text, 10, "result")
        assert "ok" in row and f"{tcp[2]:.4f}" in row and last["report"] in row
        assert "n/a" in row or f"{last['tcp_u95_mm']:.4f}" in row

        # the image pair: both loaded, from the finished job
        for view in ("x", "y"):
            width = wait_for(lambda v=view: driver.execute_script(
                f"return document.getElementById('img-{v}').naturalWidth"), 20, "image")
            assert width > 100
        # the drift plot of tool 1 with its calibration point
        wait_for(lambda: driver.find_elements("css selector", "#drift-1 svg circle.cal"), 15,
                 "drift plot")
        # the tool-health trend beside it (the calibration's figures; no limits: figures only)
        wait_for(lambda: driver.find_elements("css selector", "#health-1 circle"), 15,
                 "tool-health trend")
        assert "figures only" in driver.find_element("id", "result-tool-1").text
        shot = tmp_path / "status-page.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 20000
        if os.environ.get("PIVOTD_UPDATE_SCREENSHOTS"):
            # for the docs: a short history (verify, calibration, verify) on the drift plot
            seq = 3
            for job in (2, 1, 2):
                daemon.command(1, seq)
                daemon.wait_state(4)
                daemon.command(2, seq + 1, job=job, tool=1)
                daemon.wait_state(17, 9, timeout=90)
                seq += 2
            wait_for(lambda: len(driver.find_elements(
                "css selector", "#drift-1 svg .ver-ok, #drift-1 svg .ver-bad")) >= 6, 30,
                "verify marks")
            driver.set_window_size(1280, 1900)
            driver.save_screenshot(str(shot))
            images = REPO / "docs" / "images"
            images.mkdir(exist_ok=True)
            shutil.copy(shot, images / "status-page.png")
            shutil.copy(tmp_path / "status-page-execute.png", images / "status-page-execute.png")
    finally:
        driver.quit()
        rc, _ = daemon.terminate()
        assert rc == 0, daemon.log()


def _page(daemon: Daemon) -> str:
    return page_url(next(m for m in daemon.messages if "page http" in m))


def test_page_on_a_first_day_failure_restart_and_stop(tmp_path: Path) -> None:
    """Fake jobs (fast): before any job no broken-image icon (the placeholder instead); a
    failed job (305) shows its own message beside the code's one-line meaning, Aborted red;
    after Clear, Stopped is amber (not a fault); the favicon is served; after a restart the
    older result keeps its report link."""
    import urllib.request

    driver = _driver(tmp_path)
    env = {"PIVOTD_FAKE_JOB2_FAIL": "305", "PIVOTD_FAKE_JOB_S": "0.2"}
    daemon = Daemon(tmp_path, env=env)
    daemon2 = None
    try:
        daemon.wait_ready(timeout=60)
        url = _page(daemon)
        driver.get(url)
        wait_for(lambda: driver.find_element("id", "link").text == "live", 15, "SSE open")
        for view in ("x", "y"):  # nothing to show yet: a placeholder, no broken <img>
            assert driver.find_element("id", f"img-{view}").get_attribute("hidden") is not None
            assert driver.find_element("id", f"img-{view}-none").text == "no image yet"
        with urllib.request.urlopen(url + "favicon.ico", timeout=5) as answer:
            assert answer.status == 200 and answer.headers["Content-Type"] == "image/svg+xml"
        icon = driver.find_element("css selector", "link[rel=icon]").get_attribute("href")
        with urllib.request.urlopen(icon, timeout=5) as answer:
            assert answer.status == 200 and b"<svg" in answer.read()

        daemon.command(1, 1)
        daemon.wait_state(4)
        daemon.command(2, 2, job=1, tool=1)  # a good calibration: a report with images
        daemon.wait_state(17)
        wait_for(lambda: driver.find_element("id", "img-x").get_attribute("hidden") is None,
                 15, "the image shown once loaded")
        # the report page: x and y of a pair side by side (one row), not one column
        (report,) = (tmp_path / "state" / "reports").iterdir()
        driver.get((report / "index.html").as_uri())
        images = wait_for(lambda: [e for e in driver.find_elements("css selector", ".pair img")
                                   if e.rect["width"] > 0], 10, "the report's pair")
        x_img, y_img = images[:2]
        assert abs(x_img.rect["y"] - y_img.rect["y"]) < 2 and y_img.rect["x"] > x_img.rect["x"]
        driver.get(url)
        wait_for(lambda: driver.find_element("id", "link").text == "live", 15, "SSE again")
        daemon.command(1, 3)
        daemon.wait_state(4)
        daemon.command(2, 4, job=2, tool=1)  # verify fails with 305 at pose 3
        daemon.wait_state(9)
        wait_for(lambda: driver.find_element("id", "state").text == "Aborted", 15, "Aborted")
        wait_for(lambda: driver.find_element("id", "error-message").text, 10, "the message")
        assert driver.find_element("id", "error-code").text == "305"
        assert driver.find_element("id", "error-name").text == "ImageDoesNotFollowRobot"
        assert driver.find_element("id", "error-message").text == (
            "fake job 2: failed at pose 3 (x-image 0.00 % changed)")
        meaning = driver.find_element("id", "error-meaning").text
        assert meaning.startswith("(The image does not follow the robot: ")
        assert ".py" not in meaning
        aborted = driver.find_element("id", "st-Aborted")
        assert "bad" in aborted.get_attribute("class").split()
        daemon.command(9, 5)  # Clear -> Stopped
        daemon.wait_state(2)
        wait_for(lambda: driver.find_element("id", "state").text == "Stopped", 15, "Stopped")
        stopped = driver.find_element("id", "st-Stopped").get_attribute("class").split()
        assert "wait" in stopped and "bad" not in stopped
        fill = driver.execute_script(
            "return getComputedStyle(document.querySelector('#st-Stopped rect')).fill")
        assert fill == "rgb(217, 119, 6)", fill  # amber, not the red of Aborted
        assert driver.find_element("id", "error-message").text == ""

        # a restart: the good calibration's row keeps its report link
        status = get_json(url + "api/status")
        first_report = next(r["report"] for r in get_json(url + "api/results?tool=1")[
            "tools"][0]["results"] if r["code"] == 0)
        assert first_report and status["tools"][0]["last"]["code"] == 305
        rc, _ = daemon.terminate()
        assert rc == 0
        daemon2 = Daemon(tmp_path, env=env)
        daemon2.wait_ready(timeout=60)
        url2 = _page(daemon2)
        results = get_json(url2 + "api/results?tool=1")["tools"][0]["results"]
        assert [r["report"] is not None for r in results] == [True, True], results
        assert results[0]["report"] == first_report
        driver.get(url2)
        wait_for(lambda: driver.find_element("id", "result-tool-1").text, 15, "result row")
        # read in one go: the page may redraw the row between finding the link and reading it
        href = wait_for(lambda: driver.find_element("css selector", "#result-tool-1 a")
                        .get_attribute("href"), 15, "the result row's report link")
        assert href.endswith("/api/reports/" + results[1]["report"])
    finally:
        driver.quit()
        for d in (daemon, daemon2):
            if d is not None and d.proc.poll() is None:
                d.terminate()
