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
