"""The deploy bundle (issue 27): `hmt export` writes ONNX models split as the live step runs them and a
bundle.json; the numpy + onnxruntime step (`BundlePilot`) steers within 1e-3 of `Dispatcher.step` (and
`run_lap`) with the same task at every frame, for the paper zoo and PilotNet alone; a parity failure
writes nothing; a tampered bundle is refused in one line; the runtime runs with torch blocked."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from hmt_core.config.app import compose
from hmt_core.errors import ConfigError
from hmt_core.export import writer
from hmt_core.export.runtime import BUNDLE_FILE, BundlePilot, load_bundle
from hmt_core.models.builder import build_model, load_model_config
from hmt_core.models.checkpoint import save_checkpoint
from hmt_core.tasks import DrivingTask, TaskRegistry, get_tasks

HMT = str(Path(sys.executable).with_name("hmt"))
N = 48  # switching parity frames in the tests (runs of 12: task switches between runs)
SIM = 60  # parity frames of a simulator lap in the tests (the export's default is a whole lap, 600)


def make_checkpoints(folder: Path, names, smoothing=(0.0, 0.3, 0.5), configs=None) -> Path:
    """Seeded untrained checkpoints with non-trivial heads: the zero-initialised output layer redrawn and
    scaled so that a servant steers about +-30 (not saturated at +-100) and the MCN's task changes
    between the runs of `writer.parity_frames`."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(names):
        torch.manual_seed(i)
        cfg = (configs or {}).get(n) or load_model_config(n)[0]
        if cfg["role"] == "servant":
            cfg = {**cfg, "smoothing": smoothing[i % len(smoothing)]}
        m = build_model(cfg).eval()
        head = [x for x in m.modules() if isinstance(x, nn.Linear)][-1]
        nn.init.normal_(head.weight)
        x = torch.as_tensor(writer.parity_frames(24, m.input_shape, seed=100 + i, segment=4))
        with torch.no_grad():
            if m.role == "classifier":  # logits centred over the frames, spread 3: the argmax moves
                y = m(x[:, None])
                scale = 3.0 / (y.std(0) + 1e-6)
                head.weight.mul_(scale[:, None])
                head.bias.copy_(-y.mean(0) * scale)
            else:  # no centring (it would cancel large terms in float32): |W f| about 0.3, i.e. 30 steering
                y = m.decode_windows(m.encode(x)) / m.output_scale
                head.weight.mul_(0.3 / (y.abs().mean() + 1e-6))
                head.bias.fill_(0.05)
        # every other servant as trained with trainer.label_lead=1 (the checkpoint's stored config)
        save_checkpoint(m, folder / f"{n}.safetensors", cfg={"trainer": {"label_lead": i % 2}})
    return folder


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    ck = make_checkpoints(root / "checkpoints", ["mcn", *get_tasks().servants()])
    report = writer.export_bundle(ck, root / "bundle", handover=3, calibration={"left_us": 1100}, parity_n=N,
                                  parity_sim=SIM)
    return ck, root / "bundle", report


@pytest.fixture(scope="module")
def pilotnet(tmp_path_factory):
    root = tmp_path_factory.mktemp("pilotnet")
    ck = make_checkpoints(root / "checkpoints", ["pilotnet"])
    return ck, root / "bundle", writer.export_bundle(ck, root / "bundle", parity_n=N, parity_sim=SIM)


def test_zoo_bundle_steers_as_the_torch_step(zoo):
    ck, bundle, report = zoo
    assert set(report["parity"]) == {"sim_lap", "switching"}
    assert "expert driving five_zone" in report["parity_input"]["sim_lap"]
    for src, par in report["parity"].items():
        h = par["hierarchy"]
        assert h["max_abs_steering_diff_step"] <= 1e-3 and h["max_abs_steering_diff_run_lap"] <= 1e-3, src
        assert h["task_agreement_step"] == 1.0 and h["task_agreement_run_lap"] == 1.0, src
        assert h["frames"] == {"sim_lap": SIM, "switching": N}[src] and h["handover"] == 3
        assert par["mcn"]["task_agreement"] == 1.0
        for s in get_tasks().servants():
            assert par[s]["max_abs_steering_diff"] <= 1e-3
    assert report["parity"]["switching"]["hierarchy"]["task_switches"] >= 2
    doc = load_bundle(bundle, tasks=get_tasks())
    assert doc["schema_version"] == 1 and doc["opset"] == writer.OPSET and doc["kind"] == "hierarchy"
    assert [t["id"] for t in doc["tasks"]] == get_tasks().ids
    assert doc["calibration"] == {"left_us": 1100} and doc["handover"]["frames"] == 3
    assert doc["input"]["shape"] == [6, 94, 168] and doc["input"]["dtype"] == "uint8"
    # a recurrent servant is split in two (the per-frame encode, the window decode), the others one graph
    s2 = doc["servants"]["srn_zone2"]
    assert s2["history"] == 20 and s2["encode"] and s2["decode"] and s2["handoff"][0]["key"].endswith(":in")
    assert "model" in doc["servants"]["srn_zone1"] and doc["servants"]["srn_zone1"]["history"] == 1
    assert {s["smoothing"] for s in doc["servants"].values()} > {0.0}
    names = ["mcn", *get_tasks().servants()]
    assert {n: s["label_lead"] for n, s in doc["servants"].items()} == {n: names.index(n) % 2 for n in doc["servants"]}
    assert set(doc["files"]) == {p.name for p in bundle.iterdir()} - {BUNDLE_FILE}
    assert json.loads((bundle / writer.REPORT_FILE).read_text()) == report


def test_pilotnet_bundle_steers_as_the_torch_step(pilotnet):
    _, bundle, report = pilotnet
    for par in report["parity"].values():
        s = par["single"]
        assert s["max_abs_steering_diff_step"] <= 1e-3 and s["task_agreement_step"] == 1.0
    doc = load_bundle(bundle)
    assert doc["kind"] == "single" and doc["classifier"] is None and list(doc["servants"]) == ["pilotnet"]


@pytest.mark.parametrize("cell", ["elman", "gru", "lstm"])
def test_a_recurrent_servants_decode_is_one_native_rnn_node_with_parity(tmp_path, cell):
    """The decode graph folds the window with one ONNX RNN / GRU / LSTM node (not an unrolled loop of
    thousands of nodes), for every rnn cell, and steers within the parity limit."""
    import onnx

    cfg, _ = load_model_config("srn_zone2")
    cfg = {**cfg, "layers": [{**la, "cell": cell} if la.get("op") == "rnn" else la for la in cfg["layers"]]}
    make_checkpoints(tmp_path / "ck", ["srn_zone2"], configs={"srn_zone2": cfg})
    report = writer.export_bundle(tmp_path / "ck", tmp_path / "b", parity_n=24, parity_sim=0)
    assert report["parity"]["switching"]["srn_zone2"]["max_abs_steering_diff"] <= 1e-3
    g = onnx.load(str(tmp_path / "b" / "srn_zone2.decode.onnx")).graph
    ops = [n.op_type for n in g.node]
    assert ops.count({"elman": "RNN", "gru": "GRU", "lstm": "LSTM"}[cell]) == 1 and len(ops) < 200, len(ops)


def test_bundle_pilot_mirrors_eager_and_lazy(zoo):
    _, bundle, _ = zoo
    frames = writer.parity_frames(30, (6, 94, 168), seed=5)
    eager = [BundlePilot(bundle, eager=True).step(f) for f in frames[:1]]
    p_eager, p_lazy = BundlePilot(bundle, eager=True), BundlePilot(bundle, eager=False)
    p_warm = BundlePilot(bundle, eager=False, warm=0.3)
    a = [p_eager.step(f) for f in frames]
    b = [p_lazy.step(f) for f in frames]
    c = [p_warm.step(f) for f in frames]
    assert [d.task_id for d in a] == [d.task_id for d in b] == [d.task_id for d in c]
    assert np.allclose([d.steering for d in a], [d.steering for d in b], atol=1e-6)
    assert np.allclose([d.steering for d in a], [d.steering for d in c], atol=1e-6)
    enc = [sum(d.extra["encoded"] for d in x) for x in (a, b, c)]
    assert enc[1] <= enc[2] < enc[0]  # warm encodes ahead of the lazy path, less than eager
    assert eager[0].steering == a[0].steering


def test_a_parity_failure_exports_nothing(tmp_path, monkeypatch, pilotnet):
    ck, _, _ = pilotnet
    monkeypatch.setattr(writer, "PARITY_TOL", -1.0)
    with pytest.raises(ConfigError) as e:
        writer.export_bundle(ck, tmp_path / "b", parity_n=12, parity_sim=12)
    msg = str(e.value)
    assert "parity failed for model 'pilotnet' on the simulator lap: worst frame" in msg and len(msg.splitlines()) == 1
    assert not (tmp_path / "b").exists() and list(tmp_path.iterdir()) == []


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    return Path(shutil.copytree(src, dst))


def test_tampering_is_refused_naming_the_file(tmp_path, pilotnet):
    _, bundle, _ = pilotnet
    b = _copy(bundle, tmp_path / "b")
    data = bytearray((b / "pilotnet.onnx").read_bytes())
    data[-10] ^= 0xFF
    (b / "pilotnet.onnx").write_bytes(bytes(data))
    with pytest.raises(ConfigError, match="SHA-256 differs") as e:
        load_bundle(b)
    assert "pilotnet.onnx" in str(e.value)

    b = _copy(bundle, tmp_path / "v")
    doc = json.loads((b / BUNDLE_FILE).read_text())
    (b / BUNDLE_FILE).write_text(json.dumps({**doc, "schema_version": 99}))
    with pytest.raises(ConfigError, match="unknown bundle schema version 99") as e:
        load_bundle(b)
    assert BUNDLE_FILE in str(e.value)

    (b / BUNDLE_FILE).write_text(json.dumps({**doc, "files": {}}))
    with pytest.raises(ConfigError, match="not listed with its SHA-256"):
        load_bundle(b)


def test_a_bundle_for_another_input_or_a_broken_graph_is_refused_before_the_car_moves(tmp_path, pilotnet):
    """`hmt drive pilot=<bundle>`: a bundle whose networks take other frames than the camera's
    preprocessing gives, or whose ONNX file onnxruntime cannot load (its hash re-recorded, so only the
    load can tell), is one line naming the file and exit 2; nothing was driven."""
    _, bundle, _ = pilotnet
    b = _copy(bundle, tmp_path / "shape")
    doc = json.loads((b / BUNDLE_FILE).read_text())
    (b / BUNDLE_FILE).write_text(json.dumps({**doc, "input": {**doc["input"], "shape": [6, 66, 200]}}))
    r = subprocess.run([HMT, "drive", f"pilot={b}", "sim.laps=1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(b / BUNDLE_FILE) in r.stderr and "[6, 66, 200]" in r.stderr and "[6, 94, 168]" in r.stderr
    assert "loops" not in r.stdout

    b = _copy(bundle, tmp_path / "graph")
    (b / "pilotnet.onnx").write_bytes(b"not an onnx graph")
    doc = json.loads((b / BUNDLE_FILE).read_text())
    doc["files"]["pilotnet.onnx"] = writer.sha256(b / "pilotnet.onnx")
    (b / BUNDLE_FILE).write_text(json.dumps(doc))
    r = subprocess.run([HMT, "drive", f"pilot={b}", "sim.laps=1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(b / "pilotnet.onnx") in r.stderr and "onnxruntime cannot load it" in r.stderr

    # an execution provider this onnxruntime build lacks (a Jetson's TensorRT, here)
    with pytest.raises(ConfigError, match=r"providers: onnxruntime .* has no \['TensorrtExecutionProvider'\]"):
        BundlePilot(bundle, providers=["TensorrtExecutionProvider", "CPUExecutionProvider"])


HAIRPIN = """
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])  # tests/: make_checkpoints
import hmt_example_hairpin.plugin as hairpin
from hmt_core.plugins import get_manager
if "hairpin" not in get_manager().names:  # a checkout where the plugin's entry point is not installed
    get_manager().register(hairpin, "hairpin")
from test_export import make_checkpoints
from hmt_core.export import writer
from hmt_core.tasks import get_tasks

servants = get_tasks().servants()
ck = make_checkpoints(Path(sys.argv[2]) / "ck", ["mcn", *servants])
rep = writer.export_bundle(ck, Path(sys.argv[2]) / "bundle", parity_n=36, parity_sim=24)
print(json.dumps({"servants": servants, "parity": rep["parity"]}))
"""


def test_the_sixth_task_plugins_servant_exports_with_parity(tmp_path):
    """The example plugin's hairpin task (on the path, registered like an installed entry point): its
    servant is exported beside the zoo's, the MCN has six classes, and parity holds on both inputs."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root / "plugins" / "hmt_example_hairpin")}
    r = subprocess.run([sys.executable, "-c", HAIRPIN, str(root / "tests"), str(tmp_path)], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["servants"][-1] == "srn_hairpin" and len(out["servants"]) == 6
    for par in out["parity"].values():
        assert par["srn_hairpin"]["max_abs_steering_diff"] <= 1e-3
        assert par["hierarchy"]["task_agreement_step"] == 1.0 and par["hierarchy"]["max_abs_steering_diff_step"] <= 1e-3
    doc = load_bundle(tmp_path / "bundle")
    assert [t["name"] for t in doc["tasks"]][-1] == "hairpin" and "srn_hairpin" in doc["servants"]


def test_a_task_registry_other_than_the_plugins_is_refused(zoo):
    _, bundle, _ = zoo
    other = TaskRegistry([*list(get_tasks())[:-1], DrivingTask(id=9, name="sixth", throttle=0.3, color="red",
                                                               servant="srn_zone5")])
    with pytest.raises(ConfigError, match="task registry differs") as e:
        load_bundle(bundle, tasks=other)
    assert BUNDLE_FILE in str(e.value)


def test_the_runtime_steps_a_bundle_with_torch_blocked(zoo):
    _, bundle, _ = zoo
    frames = writer.parity_frames(16, (6, 94, 168), seed=7)
    want = [d.steering for d in map(BundlePilot(bundle).step, frames)]
    code = (
        "import sys, json\n"
        "sys.modules['torch'] = None\n"  # `import torch` raises ImportError from here on
        "import numpy as np\n"
        "from hmt_core.export.runtime import BundlePilot\n"
        f"frames = np.load({str(bundle.parent / 'frames.npy')!r})\n"
        f"p = BundlePilot({str(bundle)!r})\n"
        "print(json.dumps([p.step(f).steering for f in frames]))\n"
        "assert not [m for m in sys.modules if m.startswith(('torch', 'hmt_core.models')) and sys.modules[m]]\n"
    )
    np.save(bundle.parent / "frames.npy", frames)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert np.allclose(json.loads(r.stdout), want, atol=1e-6)


def test_hmt_export_writes_the_bundle_and_its_report(tmp_path, pilotnet):
    ck, _, _ = pilotnet
    r = subprocess.run([HMT, "export", f"checkpoints={ck}", f"out={tmp_path / 'b'}", "parity_frames=12",
                        "parity_sim=12"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "parity on 12 frames of the expert driving five_zone" in r.stdout and "opset 17" in r.stdout
    assert "pilotnet" in r.stdout.split("parity on 12 frames")[1]
    doc = load_bundle(tmp_path / "b")
    assert doc["calibration"] == {"left_us": 1100, "center_us": 1520, "right_us": 1940}
    r = subprocess.run([HMT, "export", f"checkpoints={ck}", f"out={tmp_path / 'b'}"], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 2 and "not empty" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# `hmt drive` as the car runs it, in a process where `import torch` (and mlflow) raises ModuleNotFoundError
# as it does on a car install (hmt-core[car]); at exit it prints which torch/train/evaluate modules loaded
DRIVE_NO_TORCH = """
import atexit, json, sys
for m in ("torch", "mlflow"):
    sys.modules[m] = None
atexit.register(lambda: print("LOADED " + json.dumps(sorted(m for m in sys.modules if sys.modules[m] is not None
    and m.startswith(("torch", "mlflow", "hmt_core.models.", "hmt_core.train", "hmt_core.evaluate"))))))
from hmt_core.apps.cli import main
sys.argv = ["hmt", *sys.argv[1:]]
main()
"""


def test_hmt_drive_runs_the_bundle_closed_loop_with_torch_blocked(zoo, tmp_path):
    _, bundle, _ = zoo
    r = subprocess.run([sys.executable, "-c", DRIVE_NO_TORCH, "drive", f"pilot={bundle}", "sim.laps=0",
                        "max_seconds=2", "sim.direction=cw", "profile=false"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    loops = int(r.stdout.split("sim autonomous: ")[1].split()[0])
    assert 30 <= loops <= 33, r.stdout  # 2 s of simulated time at 15 frames/s (and the run-up)
    loaded = json.loads(r.stdout.split("LOADED ")[-1])
    assert loaded == []
    # the same command with a checkpoint folder names the way out in one line, before anything moves
    ck = bundle.parent / "checkpoints"
    r = subprocess.run([sys.executable, "-c", DRIVE_NO_TORCH, "drive", f"pilot={ck}", "sim.laps=1"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and "hmt export" in r.stderr and "needs" not in r.stdout
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_car_drives_the_bundle_with_torch_blocked(zoo, tmp_path):
    """`hmt drive platform=car pilot=<bundle>` as on the car: a side-by-side video as the ZED, the board
    emulator on a pty speaking the real packets (tests/board_emulator.py), torch and MLflow absent. The
    car starts in manual; the transmitter's mode switch (released, then engaged) requests autonomous,
    the board acknowledges, the bundle drives; the end of the video ends the run in neutral and manual."""
    import cv2

    from board_emulator import Board

    _, bundle, _ = zoo
    video = tmp_path / "zed.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15, (1344, 376))
    rng = np.random.default_rng(0)
    for _ in range(45):
        w.write(rng.integers(0, 255, (376, 1344, 3), dtype=np.uint8))
    w.release()
    b = Board(rc=(1520, 1500), aux=1000)  # the mode switch released
    p = subprocess.Popen([sys.executable, "-c", DRIVE_NO_TORCH, "drive", "platform=car", f"pilot={bundle}",
                          f"deploy.camera.device={video}", f"deploy.arduino.port={b.port}", "profile=false"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert b.wait(lambda: b.count("CMD manual") >= 3, 60)
        b.aux = 2000  # engaged: request autonomous
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
        b.close()
    assert p.returncode == 0, err[-3000:]
    lines = b.lines()
    assert "MODE autonomous" in lines and b.count("CMD autonomous") >= 5, lines
    assert lines[-1] == "MODE manual" and b.mode == "manual"
    assert json.loads(out.split("LOADED ")[-1]) == []


def test_hmt_drive_with_a_bundle_steers_as_with_its_checkpoints(zoo, tmp_path):
    """The same simulated drive, once with the checkpoints (torch) and once with their bundle: the same
    laps and cones, and the lap logs' steering within the parity limit at every frame."""
    ck, bundle, _ = zoo
    out = {}
    for name, pilot in (("torch", ck), ("bundle", bundle)):
        r = subprocess.run([HMT, "drive", f"pilot={pilot}", "sim.laps=0", "max_seconds=3", "handover=3",
                            "profile=false"], capture_output=True, text=True, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-2000:]
        out[name] = [ln for ln in r.stdout.splitlines() if ln.startswith("laps ")]
    assert out["torch"] == out["bundle"] and out["torch"]


def test_the_runtime_imports_nothing_of_the_torch_side():
    import grimp

    g = grimp.build_graph("hmt_core")
    for side in ("hmt_core.models", "hmt_core.export.writer", "hmt_core.train", "hmt_core.evaluate"):
        assert not g.chain_exists("hmt_core.export.runtime", side, as_packages=True), side


def test_the_lean_zoo_exports_with_parity_and_its_servants_in_the_bundle(tmp_path):
    """zoo=lean (conf/zoo/lean.yaml): `hmt export zoo=lean` writes the lean MCN and the lean servants, the
    bundle's task rows name them (the car drives the bundle without the zoo's config), and it steers as
    the torch step does."""
    z = compose("export", ["zoo=lean", "checkpoints=x", "out=y"])
    tasks = get_tasks().with_servants(z.servants)
    ck = make_checkpoints(tmp_path / "ck", [str(z.classifier), *tasks.servants()])
    report = writer.export_bundle(ck, tmp_path / "b", classifier=str(z.classifier), servants=z.servants,
                                  parity_n=N, parity_sim=0)
    h = report["parity"]["switching"]["hierarchy"]
    assert h["max_abs_steering_diff_step"] <= 1e-3 and h["task_agreement_step"] == 1.0
    doc = load_bundle(tmp_path / "b")
    assert doc["classifier"]["name"] == "lean_mcn"
    assert [t["servant"] for t in doc["tasks"]] == [f"lean_srn_zone{i}" for i in range(1, 6)]
    with pytest.raises(ConfigError, match="servants: no driving task named 'hairpin'"):
        writer.export_bundle(ck, tmp_path / "c", classifier=str(z.classifier), servants={"hairpin": "x"})


def test_a_task_filter_goes_into_the_bundle_and_steers_as_the_torch_step(zoo, tmp_path):
    """``task_filter``: the bundle records the stay probability it was exported with, and its step filters the
    MCN's probabilities as `Dispatcher.step` does (the export's parity: the same task at every frame, the
    steering within 1e-3); on the switching frames the filter changes the task the bundle picks."""
    ck, plain_bundle, _ = zoo
    report = writer.export_bundle(ck, tmp_path / "b", task_filter=0.9, parity_n=N, parity_sim=0)
    h = report["parity"]["switching"]["hierarchy"]
    assert h["task_filter"] == 0.9 and h["task_agreement_step"] == 1.0 and h["max_abs_steering_diff_step"] <= 1e-3
    doc = load_bundle(tmp_path / "b", tasks=get_tasks())
    assert doc["task_filter"]["stay"] == 0.9 and doc["task_filter"]["source"] == "export option"
    assert load_bundle(plain_bundle)["task_filter"]["stay"] == 0.0
    frames = writer.parity_frames(N, (6, 94, 168), seed=0)
    filtered, plain = BundlePilot(tmp_path / "b"), BundlePilot(plain_bundle)
    a = [filtered.step(f).task_id for f in frames]
    b = [plain.step(f).task_id for f in frames]
    assert a != b and BundlePilot(plain_bundle, task_filter=0.9).task_filter == 0.9
    with pytest.raises(ConfigError, match="no fitted task_filter here"):
        writer.export_bundle(ck, tmp_path / "c", task_filter="auto", parity_n=N, parity_sim=0)
