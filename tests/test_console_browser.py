"""The operator console in a real browser: Debian's Chromium (headless) driven by Selenium through
Debian's chromedriver, against `swabd sim-serve` + `swabd run` (with its live feed) + `swabd
console` (with a token), in real time (~1-2 min).

One rig, two browsers at a tablet's 1280x800: the operator (token entered on the page) and a
viewer without it. The page loads and shows IDLE; the viewer cannot start a sampling; the
operator's Start changes the phase; ABORT from the page reaches the daemon; the latched fault
shows the fault table's message; the confirmed reset returns to IDLE. A screenshot of each
state goes to tests/artifacts/console/ (the paths are printed and attached to the test report
as user properties). This shared VM sometimes stalls long enough for the supervisor to fault
on its own (docs/daemon.md); the checks hold either way: the fault shown is the one the daemon
latched, with its own row of the fault table. Waits are generous; nothing is retried.
"""

from __future__ import annotations

import base64
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from swabd.app.console_settings import hash_token
from swabd.app.loopback import rig, stop_process
from swabd.app.registry import load
from swabd.core.faults import FAULT_TABLE, code_of

from .conftest import ROOT

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER), reason="chromium/chromium-driver missing: `make browser`"
)

ARTIFACTS = ROOT / "tests" / "artifacts" / "console"
TOKEN = "operator-token-for-the-browser-test"
#: waits on page state, s: generous (two browsers, the daemon and the simulator on 2 cores)
PAGE_S = 60.0
SAMPLING_S = 120.0


def _browser(profile: Path) -> Any:
    options = Options()
    options.binary_location = str(CHROMIUM)
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in CI
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1280,800",  # a 10" tablet in landscape
        f"--user-data-dir={profile}",
    ):
        options.add_argument(arg)
    return webdriver.Chrome(options=options, service=Service(executable_path=str(CHROMEDRIVER)))


def _text(driver: Any, element_id: str) -> str:
    return str(driver.find_element(By.ID, element_id).text)


def _wait(driver: Any, timeout_s: float, until: Callable[[Any], Any], what: str) -> Any:
    """``until`` true within ``timeout_s``, else a failure that says what the page showed."""
    try:
        return WebDriverWait(driver, timeout_s, poll_frequency=0.2).until(until)
    except TimeoutException:
        shown = {i: _text(driver, i) for i in ("phase", "message", "fault-message", "events")}
        driver.save_screenshot(str(ARTIFACTS / "failed.png"))
        raise AssertionError(f"no {what} within {timeout_s:g} s; the page showed {shown}") from None


@pytest.fixture
def shots(request: pytest.FixtureRequest) -> Iterator[Callable[[Any, str], Path]]:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)

    def shot(driver: Any, name: str) -> Path:
        """The whole page, not only the window (the history is below the fold)."""
        path = ARTIFACTS / f"{name}.png"
        shot = driver.execute_cdp_cmd(
            "Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True}
        )
        path.write_bytes(base64.b64decode(shot["data"]))
        request.node.user_properties.append(("screenshot", str(path)))
        print(f"screenshot: {path}")
        return path

    yield shot


def test_the_console_in_a_browser(tmp_path: Path, shots) -> None:
    config = load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))
    console_toml = tmp_path / "console.toml"  # the same file with an operator token
    stored = hash_token(TOKEN, iterations=1000)  # few iterations: the test's CPU, not security
    console_toml.write_text(
        (ROOT / "config.toml").read_text().replace('token_hash = ""', f'token_hash = "{stored}"')
    )
    live = tmp_path / "live.sock"
    browsers: list[Any] = []
    with rig(config, 3, tmp_path, "console", daemon_args=["--live-socket", str(live)]) as (
        _serve,
        daemon,
        op,
    ):
        console = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "swabd",
                "console",
                "--config",
                str(console_toml),
                "--control-socket",
                str(daemon.socket),
                "--live-socket",
                str(live),
                "--port",
                "0",
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert console.stdout is not None
            url = console.stdout.readline().split()[-1]
            operator = _browser(tmp_path / "operator")
            browsers.append(operator)
            viewer = _browser(tmp_path / "viewer")
            browsers.append(viewer)

            # the page loads: IDLE, both links up, the live tactile image
            operator.get(url)
            _wait(operator, PAGE_S, lambda d: _text(d, "phase") == "IDLE", "phase IDLE")
            _wait(operator, PAGE_S, lambda d: _text(d, "live-link") == "live: connected", "live")
            assert _text(operator, "daemon-link") == "daemon: connected"
            assert op.request("status")["live"]["clients"] == 1  # the console, on the feed
            image = operator.find_element(By.ID, "tactile-image")
            _wait(operator, PAGE_S, lambda d: image.get_attribute("href"), "a tactile image")
            assert _text(operator, "access") == "read-only"
            operator.find_element(By.ID, "token").send_keys(TOKEN)
            operator.find_element(By.ID, "btn-token").click()
            _wait(operator, PAGE_S, lambda d: _text(d, "access") == "operator", "operator access")
            shots(operator, "1-idle")

            # a second browser without the token cannot start a sampling
            viewer.get(url)
            _wait(viewer, PAGE_S, lambda d: _text(d, "phase") == "IDLE", "viewer: phase IDLE")
            assert not viewer.find_element(By.ID, "btn-start").is_enabled()
            viewer.execute_script("command('start', {reason: 'viewer'})")  # past the button
            _wait(viewer, PAGE_S, lambda d: "no operator token" in _text(d, "message"), "refusal")
            shots(viewer, "2-viewer-refused")
            assert op.request("status")["phase"] == "idle"

            # the operator's Start: the page follows the phases of the sampling
            seen: list[str] = []

            def contact_or_rest(d: Any) -> bool:
                """SAMPLE with the blob shown and a force on the wall (the swab touching the
                tissue, not only the film), or the sampling at rest (a stall's fault)."""
                phase = _text(d, "phase").lower()
                if not seen or seen[-1] != phase:
                    seen.append(phase)
                blob = d.find_element(By.ID, "blob").get_attribute("visibility") == "visible"
                try:
                    force_n = float(_text(d, "force-value"))
                except ValueError:  # "–": no force estimate
                    force_n = 0.0
                touching = phase == "sample" and blob and force_n > 0.0
                return touching or phase in ("hold", "done")

            operator.find_element(By.ID, "btn-start").click()
            _wait(operator, PAGE_S, lambda d: _text(d, "phase") != "IDLE", "a phase after IDLE")
            _wait(operator, SAMPLING_S, contact_or_rest, "contact, or the sampling at rest")
            shots(operator, "3-sampling")
            assert len([p for p in seen if p not in ("idle", "unknown")]) >= 1, seen

            # ABORT from the page reaches the daemon (its log event names the console's button)
            operator.find_element(By.ID, "btn-abort").click()
            _wait(operator, PAGE_S, lambda d: "abort: ok" in _text(d, "message"), "abort: ok")
            status = op.wait_phase(("hold",), SAMPLING_S)
            assert status["phase"] == "hold", status
            _wait(
                operator,
                PAGE_S,
                lambda d: "operator abort (console: abort button): ok" in _text(d, "events"),
                "the abort in the daemon's events",
            )

            # the latched fault with the fault table's message and what to do
            code = code_of(status["fault_code"])
            assert code is not None, status
            fault = operator.find_element(By.ID, "fault-panel")
            _wait(operator, PAGE_S, lambda d: fault.is_displayed(), "the fault panel")
            _wait(
                operator,
                PAGE_S,
                lambda d: _text(d, "fault-message") == status["fault"],
                "the latched fault",
            )
            assert _text(operator, "fault-action") == f"What to do: {FAULT_TABLE[code].operator}"
            shots(operator, "4-fault")

            # reset, confirmed on the page
            operator.find_element(By.ID, "btn-reset").click()
            assert status["fault"] in _text(operator, "reset-what")
            shots(operator, "5-reset-confirm")
            operator.find_element(By.ID, "btn-reset-yes").click()
            _wait(operator, PAGE_S, lambda d: _text(d, "phase") == "IDLE", "IDLE after the reset")
            _wait(operator, PAGE_S, lambda d: not fault.is_displayed(), "no fault after reset")
            assert op.request("status")["fault"] == ""
            history = _text(operator, "history")
            assert "hold" in history  # the aborted sampling, in the history
            shots(operator, "6-after-reset")
        finally:
            for browser in browsers:
                browser.quit()
            stop_process(console)
