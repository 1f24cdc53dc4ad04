"""The fault suite: every command ends bad input with ONE ``error: <file or key>: <problem>`` line on
stderr and exit code 2 (docs/errors.md), leaves every input file as it was (SHA-256) and leaves nothing
behind: no file in the output location, none in the current folder, none in the run folders.

The cases are generated from `CASES`, a table of (app, arguments, what the line must say). They run in
process (the app's ``main()`` with ``sys.argv`` set, Hydra's global state cleared between cases); a few
run the real ``hmt`` console script and ``python -m hmt_core.<verb>``.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib
import io
import logging
import os
import pickle
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapRecorder

HMT = str(Path(sys.executable).with_name("hmt"))
SHAPE = (376, 672, 3)
MODELS = ["mcn", "srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5", "pilotnet"]


# --- the inputs every case may name (hashed before and after each case) -------------------------------
def _lap(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with LapRecorder(path, direction="cw", track="five_zone", vehicle="xmaxx", camera="zed",
                     calibration=PwmCalibration(1000.0, 1500.0, 2000.0), frame_shape=SHAPE) as rec:
        for i in range(4):
            f = rng.integers(0, 255, SHAPE, dtype=np.uint8)
            rec.append(f, f, 1500 + 10 * i, 1600, 15.0, 100.0 + i / 15.0, zone=1)
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("inputs")
    p = {"dir": d}
    (d / "laps").mkdir()
    p["lap"] = _lap(d / "laps" / "five_zone_cw_lap00.h5")
    p["laps"] = p["lap"].parent
    p["empty"] = d / "empty.h5"
    p["empty"].write_bytes(b"")
    p["text"] = d / "notes.h5"
    p["text"].write_text("these are not the frames you are looking for\n")
    p["folder"] = d / "a_folder.h5"
    p["folder"].mkdir()
    p["empty_dir"] = d / "empty_dir"
    p["empty_dir"].mkdir()
    p["file"] = d / "a_file"
    p["file"].write_text("x\n")
    p["garbage_ckpts"] = d / "garbage_ckpts"
    p["garbage_ckpts"].mkdir()
    for n in MODELS:
        (p["garbage_ckpts"] / f"{n}.safetensors").write_bytes(b"\x01" * 64)
    p["pickle_ckpts"] = d / "pickle_ckpts"
    p["pickle_ckpts"].mkdir()
    for n in MODELS:
        (p["pickle_ckpts"] / f"{n}.safetensors").write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    p["half_ckpts"] = d / "half_ckpts"  # a folder with only the classifier
    p["half_ckpts"].mkdir()
    shutil.copyfile(p["garbage_ckpts"] / "mcn.safetensors", p["half_ckpts"] / "mcn.safetensors")
    return p


def _hashes(root: Path) -> dict[str, str]:
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(root.rglob("*")) if f.is_file()}


def _listing(root: Path) -> list[str]:
    return sorted(str(f.relative_to(root)) for f in root.rglob("*")) if root.exists() else []


# --- a read-only folder: a read-only tmpfs as root (root ignores permission bits), else chmod 0555 ------
@pytest.fixture(scope="module")
def readonly(tmp_path_factory):
    d = tmp_path_factory.mktemp("readonly")
    if os.geteuid() == 0:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(d)], capture_output=True, text=True)
        if r.returncode != 0:
            yield None, f"read-only cases need `mount -t tmpfs -o ro` as root: {r.stderr.strip() or 'not permitted'}"
            return
        try:
            yield d, None
        finally:
            subprocess.run(["umount", str(d)], check=False)
    else:
        d.chmod(0o555)
        try:
            yield d, None
        finally:
            d.chmod(0o755)


# --- the table ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    id: str
    app: str
    args: tuple[str, ...]
    says: str = ""  # the line starts with "error: " + this (after the placeholders are filled in)
    contains: str = ""  # ... and contains this
    needs_ro: bool = False


def C(id, app, *args, says="", contains="", ro=False) -> Case:
    return Case(id, app, tuple(args), says, contains, ro)


TYPE = "could not be converted to"
CASES = [
    # sim: wrong types, unknown keys, Hydra's override errors, bad values, outputs
    C("sim-laps-type", "sim", "laps=abc", says="laps: Value 'abc' of type 'str' could not be converted to int"),
    C("sim-seed-type", "sim", "seed=abc", says="seed: Value 'abc' of type 'str' could not be converted to int"),
    C("sim-frame-rate-type", "sim", "frame_rate=abc", says=f"frame_rate: Value 'abc' of type 'str' {TYPE} float"),
    C("sim-directions-not-a-list", "sim", "directions=cw", says="directions: must be a list"),
    C("sim-unknown-key", "sim", "lapz=1", says="lapz: unknown key (did you mean 'laps'?"),
    C("sim-append-existing", "sim", "+laps=1", says="laps: already in the config"),
    C("sim-unparsable", "sim", "laps=[1,", says="laps=[1,: cannot parse this override"),
    C("sim-bad-interpolation", "sim", "out_dir=${{nope}}", says="out_dir: ", contains="nope"),
    C("sim-bad-direction", "sim", "directions=[up]", says="directions must be a list of cw / ccw"),
    C("sim-unknown-track", "sim", "track=no_such_track", contains="no_such_track"),
    C("sim-out-is-a-file", "sim", "out_dir={file}", says="{file}: is a file, not a folder"),
    C("sim-out-under-a-file", "sim", "out_dir={file}/laps", says="{file}: not a directory"),
    C("sim-out-read-only", "sim", "out_dir={ro}/laps", says="{ro}: ", ro=True),
    # drive
    C("drive-sim-laps-type", "drive", "sim.laps=abc", says=f"sim.laps: Value 'abc' of type 'str' {TYPE} int"),
    C("drive-unknown-sim-key", "drive", "sim.lapz=1", says="sim.lapz: unknown key (did you mean 'laps'?"),
    C("drive-max-seconds-type", "drive", "max_seconds=soon", says=f"max_seconds: Value 'soon' of type 'str' {TYPE} float"),
    C("drive-deploy-type", "drive", "deploy.rate_hz=fast", says=f"deploy.rate_hz: Value 'fast' of type 'str' {TYPE} float"),
    C("drive-deploy-option", "drive", "deploy=boat", says="deploy=boat: no such option of config group 'deploy'"),
    C("drive-section-not-a-mapping", "drive", "deploy.camera=3", says="deploy.camera: must be a mapping"),
    C("drive-mode", "drive", "mode=flying", says="mode: must be manual, recording or autonomous"),
    C("drive-pilot-missing", "drive", "pilot={dir}/no_such_checkpoints", contains="pilot must be"),
    C("drive-pilot-empty-folder", "drive", "pilot={empty_dir}", says="{empty_dir}: "),
    C("drive-pilot-pickle", "drive", "pilot={pickle_ckpts}", contains="pickle"),
    C("drive-record-out-is-a-file", "drive", "mode=recording", "out_dir={file}", says="{file}: is a file, not a folder"),
    C("drive-record-read-only", "drive", "mode=recording", "out_dir={ro}/drive", says="{ro}: ", ro=True),
    # edit
    C("edit-no-input", "edit", "output={out}", says="edit: set input=..."),
    C("edit-no-output", "edit", "input={laps}", says="edit: set output=..."),
    C("edit-input-missing", "edit", "input={dir}/nope", "output={out}", says="{dir}/nope: "),
    C("edit-input-empty-file", "edit", "input={empty}", "output={out}", says="{empty}: empty file"),
    C("edit-input-not-hdf5", "edit", "input={text}", "output={out}", says="{text}: not an HDF5 file"),
    C("edit-input-empty-folder", "edit", "input={empty_dir}", "output={out}", says="{empty_dir}: no lap logs"),
    C("edit-output-is-a-file", "edit", "input={laps}", "output={file}", says="{file}: is a file, not a folder"),
    C("edit-output-read-only", "edit", "input={laps}", "output={ro}/frames", says="{ro}: ", ro=True),
    C("edit-bool-type", "edit", "input={laps}", "output={out}", "overwrite=perhaps", says="overwrite: ", contains="bool"),
    C("edit-unknown-key", "edit", "input={laps}", "output={out}", "compresion=gzip",
      says="compresion: unknown key (did you mean 'compression'?"),
    # train
    C("train-model-option", "train", "model=nonexistent", says="model=nonexistent: no such option of config group 'model'"),
    C("train-trainer-option", "train", "trainer=nope", says="trainer=nope: no such option of config group 'trainer'"),
    C("train-seed-type", "train", "seed=abc", says="seed: Value 'abc' of type 'str' could not be converted to int"),
    C("train-schema-key", "train", "trainer.optimiser.lr=0.1", says="trainer.optimiser: unknown key (did you mean 'optimizer'?"),
    C("train-schema-type", "train", "trainer.epochs=many", says=f"trainer.epochs: Value 'many' of type 'str' {TYPE} int"),
    C("train-ambiguous", "train", "model=mcn,srn_zone1", says="model=mcn,srn_zone1: ambiguous value"),
    C("train-unknown-top-key", "train", "sed=1", says="sed: unknown key (did you mean 'seed'?"),
    C("train-frames-without-folder", "train", "data.source=frames", says="data.frames_dir: data.source=frames needs"),
    C("train-frames-folder-missing", "train", "data=frames", "data.frames_dir={dir}/no_frames", "tracking.enabled=false",
      contains="no_frames"),
    # evaluate: bad checkpoints folders
    C("evaluate-ckpts-missing", "evaluate", "checkpoints={dir}/no_ckpts", says="{dir}/no_ckpts: no checkpoint mcn.safetensors"),
    C("evaluate-ckpts-empty", "evaluate", "checkpoints={empty_dir}", says="{empty_dir}: no checkpoint mcn.safetensors"),
    C("evaluate-ckpts-is-a-file", "evaluate", "checkpoints={file}", says="{file}: no checkpoint mcn.safetensors"),
    C("evaluate-ckpts-incomplete", "evaluate", "checkpoints={half_ckpts}", says="{half_ckpts}: no checkpoint srn_zone1"),
    C("evaluate-ckpts-garbage", "evaluate", "checkpoints={garbage_ckpts}", says="{garbage_ckpts}/mcn.safetensors: "),
    C("evaluate-ckpts-pickle", "evaluate", "checkpoints={pickle_ckpts}", says="{pickle_ckpts}/mcn.safetensors: ",
      contains="pickle"),
    C("evaluate-closed-loop-type", "evaluate", "closed_loop.laps=x", says=f"closed_loop.laps: Value 'x' of type 'str' {TYPE} int"),
    C("evaluate-experiment-option", "evaluate", "experiment=nope", says="experiment=nope: no such option"),
    # summary, runs, laplog
    C("summary-model-option", "summary", "model=nope", says="model=nope: no such option of config group 'model'"),
    C("summary-bool-type", "summary", "all=maybe", says="all: ", contains="bool"),
    C("runs-limit-type", "runs", "limit=x", says=f"limit: Value 'x' of type 'str' {TYPE} int"),
    C("runs-no-store", "runs", "paths.output_dir={out}", says="{out}/mlflow.db: no MLflow database yet"),
    C("laplog-no-files", "laplog", "check", says="files: missing value (set files=...)"),
    C("laplog-missing", "laplog", "check", "files={dir}/nope.h5", says="{dir}/nope.h5: "),
    C("laplog-empty", "laplog", "check", "files={empty}", says="{empty}: empty file"),
    C("laplog-not-hdf5", "laplog", "check", "files={text}", says="{text}: not an HDF5 file"),
    C("laplog-folder", "laplog", "check", "files={folder}", says="{folder}: is a folder"),
    # the studies
    C("demo-schema-key", "demo", "trainer.gard_clip=1", says="trainer.gard_clip: unknown key (did you mean 'grad_clip'?"),
    C("demo-seed-type", "demo", "seed=abc", says=f"seed: Value 'abc' of type 'str' {TYPE} int"),
    C("demo-experiment-option", "demo", "experiment=nope", says="experiment=nope: no such option"),
    C("demo-data-type", "demo", "data.train_laps_per_direction=lots",
      says=f"data.train_laps_per_direction: Value 'lots' of type 'str' {TYPE} int"),
    C("efficiency-base-laps-type", "efficiency", "base_laps=[2,many]", says="base_laps", contains=TYPE),
    C("efficiency-unknown-key", "efficiency", "base_lap=[2]", says="base_lap: unknown key (did you mean 'base_laps'?"),
]


def _fill(text: str, paths: dict[str, Path]) -> str:
    return text.format(**{k: str(v) for k, v in paths.items()})


_ENV_BEFORE = os.environ.get("HYDRA_FULL_ERROR", "")


def run_in_process(app: str, args: list[str], cwd: Path) -> tuple[int, str, str]:
    """The app's main() as `hmt <app> args` would run it: (exit code, stdout, stderr)."""
    module = importlib.import_module(f"hmt_core.apps.{app}")
    out, err = io.StringIO(), io.StringIO()
    old_argv, old_cwd, old_env = sys.argv, os.getcwd(), dict(os.environ)
    GlobalHydra.instance().clear()
    sys.argv = [f"hmt {app}", *args]
    code = 0
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                module.main()
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old_argv
        os.chdir(old_cwd)
        os.environ.clear()
        os.environ.update(old_env)
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None  # later tests in this worker must not see this run's Hydra config
        for logger in (logging.getLogger(), *[logging.getLogger(n) for n in logging.root.manager.loggerDict]):
            for h in list(getattr(logger, "handlers", [])):  # Hydra's handlers hold our closed streams
                logger.removeHandler(h)
                h.close()
    return code, out.getvalue(), err.getvalue()


def _check(code: int, stdout: str, stderr: str, case: Case, paths: dict[str, Path]) -> None:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert code == 2, f"exit {code}\nstdout: {stdout[-2000:]}\nstderr: {stderr[-3000:]}"
    assert len(lines) == 1, f"{len(lines)} stderr lines:\n{stderr[-3000:]}"
    line = lines[0]
    assert line.startswith("error: "), line
    if case.says:
        assert line.startswith("error: " + _fill(case.says, paths)), line
    if case.contains:
        assert _fill(case.contains, paths) in line, line


@pytest.fixture
def sandbox(tmp_path, monkeypatch, inputs, readonly):
    """Per case: an empty current folder, an output location that does not exist yet, run folders and
    data under the case's own folder (HMT_OUTPUT, HMT_DATA), and the paths the table names."""
    cwd, out, runs, data = tmp_path / "cwd", tmp_path / "out", tmp_path / "runs", tmp_path / "data"
    cwd.mkdir()
    monkeypatch.setenv("HMT_OUTPUT", str(runs))
    monkeypatch.setenv("HMT_DATA", str(data))
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    paths = {**inputs, "out": out, "cwd": cwd, "ro": readonly[0] or tmp_path / "no_ro"}
    return paths, readonly[1]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_fault(case: Case, sandbox, inputs):
    paths, ro_missing = sandbox
    if case.needs_ro and ro_missing:
        pytest.skip(ro_missing)
    before = _hashes(inputs["dir"])
    code, stdout, stderr = run_in_process(case.app, [_fill(a, paths) for a in case.args], paths["cwd"])
    _check(code, stdout, stderr, case, paths)
    assert _hashes(inputs["dir"]) == before, "an input file changed"
    assert _listing(paths["out"]) == [], "left files in the output location"
    assert _listing(paths["cwd"]) == [], "left files in the current folder"
    assert _listing(paths["cwd"].parent / "runs") == [], "left files in the run folders"
    assert _listing(paths["cwd"].parent / "data") == [], "left files in the data folder"
    if case.needs_ro:
        assert _listing(paths["ro"]) == []


def test_the_table_is_a_fault_suite():
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)
    assert {c.app for c in CASES} == {"sim", "drive", "edit", "train", "evaluate", "summary", "runs", "laplog",
                                      "demo", "efficiency"}


# --- real processes: the `hmt` console script and `python -m hmt_core.<verb>` -------------------------
PROCESS_CASES = [
    ("hmt-sim-type", [HMT, "sim", "laps=abc"], "error: laps: Value 'abc'"),
    ("module-edit-output-file", [sys.executable, "-m", "hmt_core.edit", "input={laps}", "output={file}"],
     "error: {file}: is a file"),
]


def test_faults_in_real_processes(sandbox, inputs):
    """The same contract through the `hmt` console script and a ``python -m`` shim (started together:
    each process spends its few seconds importing torch)."""
    paths, _ = sandbox
    before = _hashes(inputs["dir"])
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    procs = [(name, says, subprocess.Popen([_fill(a, paths) for a in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           text=True, cwd=paths["cwd"], env=env))
             for name, cmd, says in PROCESS_CASES]
    for name, says, p in procs:
        _, err = p.communicate(timeout=180)
        lines = err.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, f"{name}: exit {p.returncode}\n{err[-3000:]}"
        assert lines[0].startswith(_fill(says, paths)), f"{name}: {lines[0]}"
    assert _hashes(inputs["dir"]) == before
    assert _listing(paths["cwd"]) == [] and _listing(paths["out"]) == []
    assert _listing(paths["cwd"].parent / "runs") == []


def test_hydra_modes_still_work(sandbox):
    """``--help``, ``--cfg`` and ``--info`` still reach Hydra (no pre-composition in the way)."""
    paths, _ = sandbox
    code, out, err = run_in_process("sim", ["--cfg", "job"], paths["cwd"])
    assert code == 0 and "laps: 2" in out, err
    code, out, err = run_in_process("sim", ["--help"], paths["cwd"])
    assert code == 0 and "laps" in out, err
    code, out, err = run_in_process("summary", ["--info", "defaults"], paths["cwd"])
    assert code == 0 and "model/mcn" in out, err
    code, out, err = run_in_process("sim", ["-m", "lapz=1,2"], paths["cwd"])
    assert code == 2 and err.strip().startswith("error: lapz: unknown key"), err


def test_an_in_process_run_leaves_no_hydra_state_behind(sandbox):
    """The suite's in-process runs share a worker with other tests: nothing of Hydra's must stay."""
    paths, _ = sandbox
    run_in_process("sim", ["--cfg", "job"], paths["cwd"])
    assert not HydraConfig.initialized() and not GlobalHydra.instance().is_initialized()
    assert os.environ.get("HYDRA_FULL_ERROR", "") == _ENV_BEFORE
