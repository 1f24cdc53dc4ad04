"""Writers on a full disk and under a file-size limit, for real: a 2 MB tmpfs where root may mount one,
``RLIMIT_FSIZE`` in a subprocess elsewhere. Every write happens in a child process, so a crash would be
seen as its exit status (-11), not take pytest down. Also: recording names that cannot collide, a
killed car session's ``.partial.h5`` found by the editor, orphan ``.init`` files cleaned up."""
from __future__ import annotations

import hashlib
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapReader, LapRecorder, check_and_repair, remove_orphans
from hmt_core.drive.parts import LapRecorderPart
from hmt_core.errors import HmtError, LapLogFull

SHAPE = (48, 64, 3)
CAL = PwmCalibration(1000.0, 1500.0, 2000.0)
META = dict(direction="cw", track="five_zone", vehicle="xmaxx", camera="zed", calibration=CAL)
LIMIT = 3 << 20  # the file-size limit of the fallback (bytes): a little over the writers' 2 MiB headroom


def noise(i: int, side: int, shape=SHAPE) -> np.ndarray:
    """A frame that lzf cannot compress, the same for the same (i, side)."""
    return np.random.default_rng(i * 2 + side).integers(0, 255, shape, dtype=np.uint8)


@pytest.fixture
def small_disk(tmp_path):
    """(folder, file-size limit or None): a 2 MB tmpfs (limit None), or a plain folder and a limit."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True,
                       check=False) if os.geteuid() == 0 and not os.environ.get("HMT_TEST_NO_TMPFS") else None
    if r is None or r.returncode != 0:
        yield mnt, LIMIT
        return
    try:
        yield mnt, None
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def child(code: str, limit: int | None, *args, timeout=120) -> subprocess.CompletedProcess:
    """Run `code` (or a module, when `code` starts with '-m') in a child under the file-size limit."""
    def pre():
        if limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    argv = [sys.executable, *(code.split() if code.startswith("-m") else ["-c", textwrap.dedent(code)]), *args]
    return subprocess.run(argv, preexec_fn=pre, capture_output=True, text=True, timeout=timeout, check=False,
                          cwd=Path(__file__).resolve().parent.parent)


def fill(folder: Path, limit: int | None) -> None:
    """Fill the tmpfs to the last byte (nothing for the file-size-limit fallback: a real disk)."""
    if limit is not None:
        return
    with open(folder / "ballast", "wb") as fh:
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError:
            pass


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


RECORD = """
    import sys
    from tests.test_disk_full import META, SHAPE, noise
    from hmt_core.data.laplog import LapRecorder
    from hmt_core.errors import LapLogFull
    rec = LapRecorder(sys.argv[1], **META, frame_shape=SHAPE, flush_seconds=0.1, min_free_bytes=0)
    try:
        for i in range(100000):
            rec.append(noise(i, 0), noise(i, 1), 1000 + i % 900, 1500, 30.0, i / 30.0, 1)
    except LapLogFull as e:
        print(rec.n_frames, rec.n_committed, e, sep="\\n")
"""


def test_recorder_fills_the_disk_mid_lap_stops_cleanly_and_keeps_every_frame(small_disk):
    folder, limit = small_disk
    p = folder / "lap.h5"
    r = child(RECORD, limit, str(p))
    assert r.returncode == 0, r.stderr[-2000:]  # no segfault, no traceback
    n, committed, msg = r.stdout.strip().splitlines()
    assert int(n) == int(committed) > 10 and "disk full or file-size limit reached" in msg and str(p) in msg
    assert sorted(q.name for q in folder.iterdir()) == ["lap.h5"]  # no .init, no temporary file
    with LapReader(p) as lap:  # closed cleanly, in the headroom the recorder kept
        assert lap.writer_state == "clean" and len(lap) == int(n)
        for i in (0, len(lap) // 2, len(lap) - 1):
            assert np.array_equal(lap[i]["left"], noise(i, 0)) and np.array_equal(lap[i]["right"], noise(i, 1))


def test_recorder_without_its_guard_a_failed_write_is_a_crashed_file_not_a_segfault(small_disk, tmp_path):
    """The second line of defence: HDF5 itself meets the full disk (the space guard switched off)."""
    folder, limit = small_disk
    p = folder / "lap.h5"
    code = "import hmt_core.data.laplog as L\nL.SpaceGuard.ensure = lambda self, n: None\n" + textwrap.dedent(RECORD)
    r = child(code, limit, str(p))
    assert r.returncode == 0, r.stderr[-2000:]
    n, committed, msg = r.stdout.strip().splitlines()
    assert int(n) >= int(committed) > 0 and "committed frames are kept in this file" in msg
    with LapReader(p) as lap:
        assert lap.writer_state == "crashed" and len(lap) == int(committed)
        assert np.array_equal(lap[len(lap) - 1]["left"], noise(len(lap) - 1, 0))
    # repair on the full disk: one error, the original intact, nothing left over
    fill(folder, limit)
    before = sha(p)
    rlimit = None if limit is None else p.stat().st_size // 2
    r = child("-m hmt_core.laplog check", rlimit, f"files={p}", "repair=true")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {p}: "), r.stderr[-2000:]
    assert sha(p) == before and not [q for q in folder.iterdir() if q.name.startswith(".")]
    # elsewhere the same file repairs into a clean one with every committed frame
    copy = tmp_path / "copy.h5"
    copy.write_bytes(p.read_bytes())
    assert check_and_repair(copy) == (int(committed), True)
    with LapReader(copy) as lap:
        assert lap.writer_state == "clean" and len(lap) == int(committed)


def test_editor_on_a_full_disk_is_one_line_and_leaves_nothing(small_disk, tmp_path):
    folder, limit = small_disk
    laps = tmp_path / "laps"
    laps.mkdir()
    src = laps / "lap.h5"
    with LapRecorder(src, **META, frame_shape=(188, 336, 3)) as rec:
        for i in range(60):
            rec.append(noise(i, 0, (188, 336, 3)), noise(i, 1, (188, 336, 3)), 1500, 1500, 15.0, i / 15.0, 1)
    before = sha(src)
    out = folder / "frames"
    r = child("-m hmt_core.edit", limit, f"input={laps}", f"output={out}", "progress=false")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert lines[0].startswith(f"error: {out}") and "file-size limit" in lines[0]
    assert sha(src) == before and list(out.iterdir()) == []  # no output, no temporary file


def test_repair_on_a_read_only_disk_is_one_line(small_disk):
    folder, limit = small_disk
    if limit is not None:
        pytest.skip("needs a tmpfs to remount read-only")
    p = folder / "lap.h5"
    code = "import hmt_core.data.laplog as L\nL.SpaceGuard.ensure = lambda self, n: None\n" + textwrap.dedent(RECORD)
    assert child(code, None, str(p)).returncode == 0
    (folder / "ballast").unlink(missing_ok=True)
    before = sha(p)
    subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)
    try:
        r = child("-m hmt_core.laplog check", None, f"files={p}", "repair=true")
    finally:
        subprocess.run(["mount", "-o", "remount,rw", str(folder)], check=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "read-only" in lines[0], r.stderr[-2000:]
    assert sha(p) == before and sorted(q.name for q in folder.iterdir()) == ["lap.h5"]


def test_sim_on_a_small_file_size_limit(tmp_path):
    out = tmp_path / "laps"
    r = child("-m hmt_core.sim", 12 << 20, "laps=1", "directions=[ccw]", "frame_rate=5", f"out_dir={out}",
              "progress=false", "profile=false")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert "disk full or file-size limit reached" in lines[0] and "the incomplete lap was removed" in lines[0]
    assert list(out.iterdir()) == []  # a rerun records the lap again: no partial lap under its name


def test_recorder_refuses_to_start_without_room(tmp_path):
    with pytest.raises(LapLogFull, match="MB free"):
        LapRecorder(tmp_path / "lap.h5", **META, frame_shape=SHAPE, min_free_bytes=10**18)
    assert list(tmp_path.iterdir()) == []
    r = child("""
        import sys
        from tests.test_disk_full import META
        from hmt_core.data.laplog import LapRecorder
        from hmt_core.errors import cli_errors
        with cli_errors():
            LapRecorder(sys.argv[1], **META)
    """, 1 << 20, str(tmp_path / "lap.h5"))
    assert r.returncode == 2 and "file-size limit (ulimit -f)" in r.stderr and len(r.stderr.splitlines()) == 1


# --- names that cannot collide, crashed sessions, orphans ---------------------------------------------------------
def car_part(folder: Path) -> LapRecorderPart:
    stamp = "20250101-120000"  # both sessions started within the same second
    return LapRecorderPart(lambda lap: folder / f"car_{stamp}.h5", **META, keep_partial_lap=True,
                           frame_shape=SHAPE)


def frame_record(i: int) -> dict:
    return {"mode": "recording", "lap": 0, "cam/left": noise(i, 0), "cam/right": noise(i, 1),
            "act/steering_pwm": 1000 + i, "act/throttle_pwm": 1500, "time": i / 15.0, "cam/frame_rate": 15.0,
            "zone": 1}


def test_two_car_sessions_in_the_same_second_never_share_a_file(tmp_path):
    a, b = car_part(tmp_path), car_part(tmp_path)
    for i in range(40):
        a.run(frame_record(i))
        if i < 25:
            b.run(frame_record(i))
    a.shutdown()
    b.shutdown()
    (pa,), (pb,) = a.written, b.written
    assert pa != pb and pa.name.startswith("car_20250101-120000-") and pb.name.startswith("car_20250101-120000-")
    assert sorted(os.listdir(tmp_path)) == sorted([pa.name, pb.name])
    with LapReader(pa) as la, LapReader(pb) as lb:
        assert (len(la), len(lb)) == (40, 25) == (a.frames, b.frames)


def test_deterministic_names_never_delete_a_live_recording(tmp_path):
    """The simulator's names carry no suffix: a second recorder of the same lap is refused while the first
    writes it (it used to delete the first one's live file)."""
    def sim_part():
        return LapRecorderPart(lambda lap: tmp_path / "five_zone_cw_seed0_lap00.h5", **META, frame_shape=SHAPE)
    a = sim_part()
    a.run(frame_record(0))
    with pytest.raises(HmtError, match="another recorder is writing this lap now"):
        sim_part().run(frame_record(0))
    for i in range(1, 10):
        a.run(frame_record(i))
    a._close(complete=True)
    with LapReader(tmp_path / "five_zone_cw_seed0_lap00.h5") as lap:
        assert len(lap) == 10


def test_a_killed_car_session_is_found_and_edited_by_the_editor(tmp_path):
    laps = tmp_path / "laps"
    laps.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from pathlib import Path
        from tests.test_disk_full import car_part, frame_record
        part = car_part(Path({str(laps)!r}))
        for i in range(30):
            part.run(frame_record(i))
            time.sleep(0.02)
        part._rec.flush()
        print("ready", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parent.parent)
    try:
        assert proc.stdout.readline().strip() == "ready"
        (partial,) = laps.iterdir()
        assert partial.name.endswith(".partial.h5")
        r = subprocess.run([sys.executable, "-m", "hmt_core.edit", f"input={laps}", f"output={tmp_path / 'f1'}",
                            "progress=false"], capture_output=True, text=True, check=False, timeout=120)
        assert r.returncode == 2 and "being recorded now" in r.stdout + r.stderr  # a live one is skipped
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    out = tmp_path / "frames"
    r = subprocess.run([sys.executable, "-m", "hmt_core.edit", f"input={laps}", f"output={out}", "progress=false"],
                       capture_output=True, text=True, check=False, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"note: {partial}: an unfinished recording (its recorder died" in r.stdout
    assert "30 committed frames" in r.stdout
    (frames,) = out.iterdir()
    assert frames.name == partial.name.removesuffix(".h5") + ".frames.h5"


def test_orphan_init_files_are_cleaned_by_the_next_recorder_and_by_repair(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    old = time.time() - 3600
    orphan = tmp_path / f".car_x.partial.h5.{dead.pid}-0123abcd.init"
    young = tmp_path / f".car_y.partial.h5.{dead.pid}-0123abce.init"
    mine = tmp_path / f".car_z.partial.h5.{os.getppid()}-0123abcf.init"  # a live process's file: kept
    for q in (orphan, young, mine):
        q.write_bytes(b"half a file")
    os.utime(orphan, (old, old))
    os.utime(mine, (old, old))
    with LapRecorder(tmp_path / "lap.h5", **META, frame_shape=SHAPE) as rec:
        rec.append(noise(0, 0), noise(0, 1), 1500, 1500, 15.0, 0.0, 1)
    assert not orphan.exists() and young.exists() and mine.exists()
    os.utime(young, (old, old))
    check_and_repair(tmp_path / "lap.h5")
    assert not young.exists() and mine.exists()
    assert remove_orphans(tmp_path) == []
