"""`hmt view`, the lap browser, in a real headless browser (Playwright + Debian's chromium) against a real
uvicorn server over real simulator lap logs: the lap list, scrubbing (pixels against the lap log),
labelling (the zone spec written, then the editor's zones), the checkpoints' overlay, bad input (no
laps, a crashed lap, an overlapping zone spec: messages on the page and in the log, inputs unchanged),
and the H.264 export. With HMT_SCREENSHOTS=<folder> (make screenshots) the pages are saved as PNGs."""
import base64
import hashlib
import json
import shutil
import signal
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from starlette.staticfiles import StaticFiles

from hmt_core.data.editor import ZONES_VERSION, process_lap
from hmt_core.data.frames import FramesFile
from hmt_core.data.laplog import LapReader
from hmt_core.drive.monitor import ServerThread
from hmt_core.drive.record import record_laps
from hmt_core.errors import HmtError
from hmt_core.models.builder import build_model
from hmt_core.models.checkpoint import save_checkpoint
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.data.preprocess import stereo_to_input
from hmt_core.models.checkpoint import load_models
from hmt_core.tasks import get_tasks
from hmt_core.view.laps import find_lap, runs
from hmt_core.view.server import LapBrowser, make_app
from hmt_core.view.video import export_lap

from conftest import randomize_head, shot

RATE = 3.0  # frames per second of the recorded laps: ~95 frames a lap, same code as 15


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1100, "height": 900})
    pg = ctx.new_page()
    yield pg
    ctx.close()


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def shas(folder) -> dict:
    return {p.name: sha(p) for p in sorted(Path(folder).iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def laps(tmp_path_factory) -> Path:
    """One simulator lap each way, as `hmt sim` records them."""
    out = tmp_path_factory.mktemp("laps")
    record_laps(out, 1, frame_rate=RATE, progress=False)
    return out


class Served:
    def __init__(self, folder, **kw):
        self.log: list[str] = []
        self.browser = LapBrowser(folder, log=self.log.append, **kw)
        self.server = ServerThread(make_app(self.browser)).start()
        self.url = self.server.url

    def stop(self):
        self.server.stop()


@pytest.fixture(scope="module")
def served(laps):
    s = Served(laps)
    yield s
    s.stop()


def open_lap(page, served, name: str) -> dict:
    page.goto(f"{served.url}/lap/{name}")
    page.wait_for_selector("body[data-loaded='1']")
    return json.loads(urllib.request.urlopen(f"{served.url}/api/laps/{name}").read())


PIXELS = """(eye) => { const img = document.getElementById(eye); const c = document.createElement('canvas');
  c.width = img.naturalWidth; c.height = img.naturalHeight; c.getContext('2d').drawImage(img, 0, 0);
  return c.toDataURL('image/png'); }"""


def shown_frame(page, eye: str) -> np.ndarray:
    """The pixels the page shows for one eye, RGB, read back from the browser (a lossless PNG of a canvas)."""
    url = page.evaluate(PIXELS, eye)
    png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
    return cv2.imdecode(png, cv2.IMREAD_COLOR)[:, :, ::-1]


def test_the_lap_list_shows_the_simulator_laps(page, served, laps):
    page.goto(served.url + "/")
    page.wait_for_selector("body[data-loaded='1']")
    rows = page.locator("#laps tbody tr")
    files = sorted(p.name for p in laps.glob("*.h5"))
    assert rows.count() == len(files) == 2
    for name in files:
        with LapReader(laps / name) as lap:
            n, direction = len(lap), lap.direction
            zones = sorted(set(lap.array("zone").tolist()))
        cells = page.locator(f"tr[data-lap='{name}'] td").all_inner_texts()
        assert cells[0] == name and cells[1] == direction and cells[2] == str(n)
        assert float(cells[3].split()[0]) == pytest.approx(n / RATE, abs=0.1)
        assert [int(z) for z in page.locator(f"tr[data-lap='{name}'] .chip").all_inner_texts()] == zones
        assert cells[5] == "clean"
    shot(page, "view-laps.png")


def test_scrubbing_shows_the_recorded_frame(page, served, laps):
    name = sorted(p.name for p in laps.glob("*.h5"))[0]
    info = open_lap(page, served, name)
    with LapReader(laps / name) as lap:
        # a simulated lap: the noise-free expert's steering beside the recorded, in the series and the page
        assert info["expert_steering"] == pytest.approx(lap.array("expert_steering").tolist(), abs=1e-3)
        assert "noise-free expert (simulator)" in page.locator("#legend").inner_text()
        for k in (0, 37, info["frames"] - 1):
            page.locator("#scrub").fill(str(k))
            page.wait_for_selector(f"#left[data-shown='{k}']")
            page.wait_for_selector(f"#right[data-shown='{k}']")
            for eye in ("left", "right"):
                assert np.array_equal(shown_frame(page, eye), lap[k][eye]), (k, eye)
            assert page.locator("#frame-label").inner_text().startswith(f"frame {k} /")
        page.locator("#scrub").fill("10")
        page.wait_for_selector("#left[data-shown='10']")
        page.locator("#play").focus()
        page.keyboard.press("ArrowRight")  # the keyboard steps one frame
        page.wait_for_selector("#left[data-shown='11']")
        assert np.array_equal(shown_frame(page, "left"), lap[11]["left"])
        assert not np.array_equal(lap[10]["left"], lap[11]["left"])  # the comparison can tell frames apart


def test_labelling_a_boundary_writes_the_zone_spec_and_the_editor_uses_it(page, served, laps, tmp_path):
    name = sorted(p.name for p in laps.glob("*.h5"))[0]
    before = shas(laps)
    info = open_lap(page, served, name)
    n, log_runs = info["frames"], info["runs"]
    # the boundary with room on both sides, dragged 3 frames later
    k = next(k for k in range(1, len(log_runs)) if log_runs[k - 1]["end"] - log_runs[k - 1]["start"] >= 5
             and log_runs[k]["end"] - log_runs[k]["start"] >= 5)
    b0 = log_runs[k]["start"]
    handle = page.locator(f"#ribbon .handle[data-boundary='{k}']")
    assert handle.get_attribute("data-frame") == str(b0)
    box, rb = handle.bounding_box(), page.locator("#ribbon").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(rb["x"] + (b0 + 1.5) / n * rb["width"], rb["y"] + 10, steps=3)
    page.mouse.move(rb["x"] + (b0 + 3) / n * rb["width"], rb["y"] + 10, steps=3)
    page.mouse.up()
    assert page.locator(f"#ribbon .handle[data-boundary='{k}']").get_attribute("data-frame") == str(b0 + 3)
    # exclude frames 5..8 (inclusive): saved as zone -1
    page.locator("#scrub").fill("5")
    page.click("#ex-start")
    page.locator("#scrub").fill("8")
    page.click("#ex-end")
    page.click("#save")
    page.wait_for_selector("#status[data-saved='1']")
    shot(page, "view-lap.png")

    expected = np.array(info["zone_log"])
    expected[b0:b0 + 3] = log_runs[k - 1]["zone"]
    expected[5:9] = -1
    spec_path = laps / "zones.yaml"
    spec = yaml.safe_load(spec_path.read_text())
    assert spec["format"] == "hmt-zones" and spec["version"] == ZONES_VERSION
    assert spec["laps"] == {name[:-3]: runs(expected)}
    assert "wrote" in served.log[-1] and name in served.log[-1]
    after = shas(laps)
    assert after.pop("zones.yaml") and after == before  # the lap logs are untouched
    # the editor's next run labels the frames from the spec
    dst = tmp_path / "frames.h5"
    process_lap(laps / name, dst, zone_spec=spec_path, allow_unlabelled=True, progress=False)
    with FramesFile(dst) as f:
        assert np.array_equal(np.asarray(f.zone[:]), expected)
    # the page shows the saved labels on the next visit
    again = open_lap(page, served, name)
    assert again["zone"] == expected.tolist() and again["spec_ranges"] == runs(expected)
    spec_path.unlink()


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> Path:
    """Untrained checkpoints of the MCN and the five SRNs (random heads: the tasks they pick vary)."""
    root = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    for i, n in enumerate(["mcn", *get_tasks().servants()]):
        save_checkpoint(randomize_head(build_model(n), std=0.3, seed=i), root / f"{n}.safetensors")
    return root


def test_checkpoints_overlay_the_mcn_and_every_servant(page, laps, checkpoints):
    s = Served(laps, checkpoints=checkpoints)
    try:
        name = sorted(p.name for p in laps.glob("*.h5"))[1]
        open_lap(page, s, name)
        page.wait_for_selector("body[data-overlay='1']", timeout=60000)
        ov = json.loads(urllib.request.urlopen(f"{s.url}/api/laps/{name}/overlay").read())
        # the same numbers as the dispatcher over the lap's frames
        tasks = get_tasks()
        d = Dispatcher.from_registry(load_models(checkpoints, ["mcn", *tasks.servants()]), tasks=tasks)
        with LapReader(laps / name) as lap:
            x = np.stack([stereo_to_input(f["left"], f["right"]) for f in lap])
            zones = lap.array("zone")
        run = d.run_lap(x)
        assert ov["task_id"] == run["task_id"].tolist()
        assert np.allclose(ov["steering"], run["steering"], atol=1e-3)
        assert set(ov["servants"]) == {str(t.id) for t in tasks}
        assert np.allclose(ov["servants"]["3"], d.servant_lap(3, x), atol=1e-3)
        wrong = np.flatnonzero(run["task_id"] != zones).tolist()
        assert ov["wrong"] == wrong and 0 < len(wrong) < len(zones)
        assert f"MCN wrong ({len(wrong)} frames" in page.locator("#legend").inner_text()
        page.locator("#scrub").fill(str(wrong[0]))
        assert "(wrong)" in page.locator("#now").inner_text()
        shot(page, "view-lap-checkpoints.png")
    finally:
        s.stop()


# --- bad input -------------------------------------------------------------------------------------------
CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from hmt_core.data.calibration import PwmCalibration
    from hmt_core.data.laplog import LapRecorder
    rec = LapRecorder(sys.argv[1], direction="cw", track="five_zone", vehicle="xmaxx", camera="zed",
                      calibration=PwmCalibration(1000.0, 1500.0, 2000.0), frame_shape=(48, 64, 3), flush_seconds=0.2)
    for i in range(30):
        f = np.full((48, 64, 3), i * 8, np.uint8)
        rec.append(f, f, 1500 + 10 * i, 1600, 10.0, i / 10.0, zone=1 + (i // 10))
    time.sleep(0.3)
    print("hang", flush=True)
    time.sleep(60)
""")


def crashed_lap(folder: Path) -> Path:
    path = folder / "car_crashed.h5"
    script = folder.parent / "crash_child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "hang"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    return path


def test_bad_input_messages_and_nothing_recorded_is_modified(page, laps, tmp_path):
    # a folder with no laps
    empty = tmp_path / "empty"
    empty.mkdir()
    s = Served(empty)
    try:
        page.goto(s.url + "/")
        page.wait_for_selector("body[data-loaded='1']")
        assert "no lap logs" in page.locator("#message").inner_text()
        assert page.locator("#laps tbody tr").count() == 0
        assert any("no lap logs" in line for line in s.log)
    finally:
        s.stop()
    # a crashed lap, a file that is no lap log, and an overlapping zone spec
    bad = tmp_path / "bad"
    bad.mkdir()
    crashed = crashed_lap(bad)
    good = sorted(laps.glob("*.h5"))[0]
    shutil.copy(good, bad / good.name)
    (bad / "notes.h5").write_text("not HDF5")
    (bad / "zones.yaml").write_text(f"laps:\n  {good.stem}:\n    - [0, 20, 1]\n    - [10, 30, 2]\n")
    before = shas(bad)
    s = Served(bad)
    try:
        page.goto(s.url + "/")
        page.wait_for_selector("body[data-loaded='1']")
        row = page.locator("tr[data-lap='car_crashed.h5']")
        assert row.get_attribute("data-state") == "crashed"
        assert "crashed" in row.inner_text() and "hmt laplog check" in row.inner_text()
        assert row.locator("button.repair").is_visible()
        assert page.locator("tr[data-lap='notes.h5']").get_attribute("data-state") == "error"
        assert "overlap" in page.locator("#spec-error").inner_text()
        assert any("writer died" in line for line in s.log) and any("notes.h5" in line for line in s.log)
        shot(page, "view-bad-input.png")
        # the crashed lap's page: its committed frames, the message
        info = open_lap(page, s, crashed.name)
        assert info["writer_state"] == "crashed" and 0 < info["frames"] <= 30
        assert "writer died" in page.locator("#message").inner_text()
        # the lap the spec overlaps on: the message, and saving is refused (the spec is not overwritten)
        open_lap(page, s, good.name)
        assert "overlap" in page.locator("#message").inner_text()
        page.click("#save")
        page.wait_for_function("document.getElementById('status').textContent === 'not saved'")
        assert "fix or remove the file first" in page.locator("#message").inner_text()
        assert shas(bad) == before  # browsing changed nothing, byte for byte
        # the offered repair, on request: a clean file, the original kept
        page.goto(s.url + "/")
        page.wait_for_selector("body[data-loaded='1']")
        page.locator("tr[data-lap='car_crashed.h5'] button.repair").click()
        page.wait_for_selector("tr[data-lap='car_crashed.h5'][data-state='clean']")
        assert sha(bad / "car_crashed.h5.crashed") == before["car_crashed.h5"]
    finally:
        s.stop()


def _view(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hmt_core.apps.cli", "view", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_export_writes_an_h264_mp4_the_browser_plays(page, laps, tmp_path):
    name = sorted(p.name for p in laps.glob("*.h5"))[0]
    out = tmp_path / "lap.mp4"
    n = export_lap(laps / name, out)
    with LapReader(laps / name) as lap:
        assert n == len(lap)
        first = lap[0]["left"]
    cap = cv2.VideoCapture(str(out))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode().lower()
    ok, img = cap.read()
    count = 1
    while cap.read()[0]:
        count += 1
    cap.release()
    assert fourcc in ("avc1", "h264") and ok and count == n
    # the frame is the lap's (below the text band, above the steering bar; lossy, so roughly)
    assert np.abs(img[40:300, :, ::-1].astype(int) - first[40:300].astype(int)).mean() < 6
    # and a browser plays it (served by a real server beside a page that embeds it)
    (tmp_path / "index.html").write_text("<video id='v' muted preload='auto' src='lap.mp4'></video>")
    srv = ServerThread(StaticFiles(directory=str(tmp_path))).start()
    try:
        page.goto(srv.url + "/index.html")
        assert page.evaluate("document.getElementById('v').canPlayType('video/mp4; codecs=\"avc1.42E01E\"')")
        page.wait_for_function("document.getElementById('v').readyState >= 2", timeout=20000)
        assert page.evaluate("document.getElementById('v').videoWidth") == first.shape[1]
    finally:
        srv.stop()


def test_cli_errors_are_one_line(tmp_path):
    r = _view(f"data={tmp_path / 'nowhere'}", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'nowhere'}: no such folder (data= names a folder of lap logs)"]
    with pytest.raises(HmtError, match="no such lap in the data folder"):  # export=<a lap that is not there>
        find_lap(tmp_path, "nope.h5")
