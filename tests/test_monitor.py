"""The drive loop's live monitor (`hmt drive monitor=true`): the real `hmt drive` on the simulator in a
subprocess, its page in a real headless browser (Playwright + Debian's chromium): a live frame, the mode
button changes the loop's mode, a change without the token is refused; and the mode-request sources
combined as on the car. With HMT_SCREENSHOTS=<folder> (make screenshots) the page is saved as a PNG."""
import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from hmt_core.drive.hardware import SwitchRequest
from hmt_core.drive.monitor import LatestRequest, Monitor, MonitorRequest, monitor_settings

from conftest import shot

class Drive:
    """`hmt drive` in a subprocess; its stdout lines are collected by a thread."""

    def __init__(self, *args):
        self.proc = subprocess.Popen([sys.executable, "-m", "hmt_core.apps.cli", "drive", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in self.seen:
                m = re.search(pattern, line)
                if m:
                    return m
            try:
                self.seen.append(self.lines.get(timeout=0.5))
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
        raise AssertionError(f"no line matching {pattern!r} in {self.seen}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(30)
        finally:
            self.proc.kill() if self.proc.poll() is None else None


@pytest.fixture(scope="module")
def drive():
    d = Drive("platform=sim", "mode=autonomous", "pilot=expert", "sim.laps=0", "max_seconds=0", "profile=true",
              "monitor.enabled=true", "monitor.port=0")
    try:
        m = d.wait_for(r"monitor: (http://127\.0\.0\.1:\d+)/\?token=(\S+)")
        d.url, d.token = m.group(1), m.group(2)
        end = time.monotonic() + 120  # the server is up before the loop is built: wait for its first loop
        while state(d.url)["loop"] is None and time.monotonic() < end and d.proc.poll() is None:
            time.sleep(0.2)
        yield d
    finally:
        d.stop()


def post(url: str, body: dict, token: str | None = None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/json"}
    if token is not None:
        headers["X-HMT-Token"] = token
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def state(url: str) -> dict:
    with urllib.request.urlopen(url + "/api/state", timeout=10) as r:
        return json.loads(r.read())


def test_the_page_shows_a_live_frame_and_the_mode_button_changes_the_loop(browser, drive):
    page = browser.new_page(viewport={"width": 1000, "height": 760})
    try:
        page.goto(f"{drive.url}/?token={drive.token}")
        page.wait_for_selector("#left[data-loop]")
        first = int(page.get_attribute("#left", "data-loop"))
        page.wait_for_function(f"+document.getElementById('left').dataset.loop > {first}")  # live: it moves on
        # the frame is a camera frame of the simulator (the ground and the cones, not a blank image)
        jpg = urllib.request.urlopen(drive.url + "/api/frame/left.jpg", timeout=10).read()
        img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (376, 672, 3) and img.std() > 10
        page.wait_for_function("document.getElementById('left').naturalWidth === 672")
        assert page.locator("#mode").inner_text() == "autonomous"
        assert page.locator("#task").inner_text() != "-"  # the pilot's task
        assert "ms" in page.locator("#timing").inner_text()
        assert page.locator("#mode-recording").is_disabled()  # this run was built for manual and autonomous
        shot(page, "monitor.png")
        page.click("#mode-manual")
        page.wait_for_selector("body[data-mode='manual']")
        drive.wait_for(r"^mode: manual \(monitor\)$")
        loop = state(drive.url)["loop"]
        page.wait_for_function(f"+document.getElementById('left').dataset.loop > {loop}")  # still running
        assert state(drive.url)["mode"] == "manual" and page.locator("#mode-manual.active").count() == 1
        page.click("#mode-autonomous")
        page.wait_for_selector("body[data-mode='autonomous']")
        drive.wait_for(r"^mode: autonomous \(monitor\)$")
    finally:
        page.close()


def test_a_change_without_the_token_is_refused(browser, drive):
    before = state(drive.url)["mode"]
    for token in (None, "wrong", ""):
        code, body = post(drive.url + "/api/control/mode", {"value": "manual"}, token)
        assert code == 403 and "token" in body["error"]
    page = browser.new_page()
    try:
        page.goto(drive.url + "/")  # the page without ?token=: it shows the refusal
        page.wait_for_selector("#mode-manual:not([disabled])")
        page.click("#mode-manual")
        page.wait_for_function("document.getElementById('message').textContent.includes('token')")
    finally:
        page.close()
    time.sleep(0.3)  # (not a timing assertion: a refused request must not change the mode a moment later)
    assert state(drive.url)["mode"] == before
    code, body = post(drive.url + "/api/control/mode", {"value": "recording"}, drive.token)
    assert code == 422 and "recording" in body["error"]  # not a mode this run was built with
    code, body = post(drive.url + "/api/control/nope", {"value": "x"}, drive.token)
    assert code == 404


def test_ctrl_c_ends_the_run_with_its_report(drive):
    assert drive.stop() == 0  # the server thread neither keeps the process alive nor hides the report
    drive.wait_for(r"^stopped \(Ctrl-C\)$")
    drive.wait_for(r"^sim autonomous: \d+ loops")
    drive.wait_for(r"^\| monitor ")  # the monitor part is timed like every part of the loop


def test_page_and_switch_requests_combine_latest_wins():
    """On the car the page is one more mode-request source beside the transmitter's switch."""

    class Link:
        status = None

    link, page = Link(), MonitorRequest()
    switch = SwitchRequest("autonomous")
    both = LatestRequest(switch, page)

    def aux(us):
        link.status = type("S", (), {"rc_aux_us": us})()

    aux(1000)
    assert both.desired(link) == "manual"
    page.ask("autonomous")  # a click: the switch staying low does not undo it
    assert both.desired(link) == "autonomous" and both.desired(link) == "autonomous"
    aux(2000)  # the switch moved up: autonomous (armed: it was seen low first)
    assert both.desired(link) == "autonomous"
    aux(1000)  # the switch moved down: manual wins over the earlier click
    assert both.desired(link) == "manual"
    page.ask("manual")
    page.ask("autonomous")  # the same value again counts as a new request
    assert both.desired(link) == "autonomous"


def test_settings_and_loopback_default():
    assert monitor_settings({"monitor": False}) is None
    assert monitor_settings({"monitor": {"enabled": False, "host": "0.0.0.0"}}) is None
    assert monitor_settings({"monitor": True}) == {"host": "127.0.0.1", "port": 8765}
    assert monitor_settings({"monitor": {"enabled": True, "port": 0}}) == {"host": "127.0.0.1", "port": 0}
    m = Monitor(port=0)
    assert m.host == "127.0.0.1" and len(m.token) >= 16
