"""DAgger's data (hmt_core.drive.record.Takeover, ``record_laps(driver=...)``, ``data.pilot_laps``): a network
drives the simulator, the expert takes the wheel off the line, every frame keeps the noise-free expert's
steering; real recordings (5 fps laps), real checkpoints, real Hydra composition."""
from __future__ import annotations

import numpy as np
import pytest

from hmt_core.apps import demo as demo_app
from hmt_core.config import compose
from hmt_core.config.schema import validate
from hmt_core.data.frames import FramesFile
from hmt_core.data.laplog import LapReader
from hmt_core.drive.record import Takeover, record_laps
from hmt_core.errors import ConfigError
from hmt_core.interfaces import Decision, Pilot
from hmt_core.models.builder import build_model
from hmt_core.models.checkpoint import read_checkpoint_meta, save_checkpoint
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import get_tasks
from hmt_core.train import laps as train_data

from conftest import randomize_head

RATE = 5.0
SMALL = ("{generated: 2, seed: 3, tasks: [straightaway,swerve,tight_turn,gradual_turn,chicane], pieces: [5, 5], "
         "straight: [1.5, 2.5], max_radius: 3.0}")


class Constant(Pilot):
    """Steers `steering` whatever it sees, and counts the frames it was given."""

    def __init__(self, steering: float):
        self.steering, self.frames = float(steering), []

    def reset(self):
        pass

    def step(self, frame, **telemetry):
        assert frame is not None and frame.shape == (6, 94, 168) and frame.dtype == np.uint8
        self.frames.append(int(telemetry["lap"]))
        return Decision(1, "straightaway", np.ones(1), self.steering, 0.5)


def test_the_expert_drives_from_beyond_takeover_until_back_within_giveback():
    net, expert = Constant(10.0), Constant(-10.0)
    t = Takeover(net, expert, free=0.5, takeover=0.5, giveback=0.2)  # beyond 0.25 m: the expert, back within 0.1 m
    frame = np.zeros((6, 94, 168), np.uint8)
    offsets = [0.0, 0.2, -0.3, 0.2, 0.11, -0.09, 0.24, 0.26, 0.15, 0.0]
    who = [t.step(frame, offset=o, lap=0).steering for o in offsets]
    assert who == [10, 10, -10, -10, -10, 10, 10, -10, -10, 10]
    assert (t.frames, t.expert_frames, t.takeovers) == (10, 5, 2)
    assert len(net.frames) == len(expert.frames) == 10  # both step on every frame, whoever drives
    with pytest.raises(ConfigError, match="need 0 < giveback < takeover <= 1"):
        Takeover(net, expert, free=0.5, takeover=0.2, giveback=0.3)


def test_a_network_that_does_not_steer_drives_until_the_expert_takes_over(tmp_path):
    """A driver that never steers, on the five-zone track: it drives the straights, the expert every turn; the
    recorded steering is whoever drove, the expert's label is on every frame."""
    net, rep = Constant(0.0), {}
    (path,) = record_laps(tmp_path, 1, seed=0, frame_rate=RATE, directions=("cw",), progress=False, report=rep,
                          driver=net)
    d = rep["directions"]["cw"]
    assert d["takeovers"] >= 5 and 0 < d["expert_frames"] < d["driven_frames"] == len(net.frames)
    assert -1 in net.frames and 0 in net.frames  # it drove the run-up too: every frame rendered for it
    with LapReader(path) as lap:
        pwm = lap.array("steering_pwm").astype(np.float64)
        expert = lap.array("expert_steering").astype(np.float64)
    centre = round(float(SimSetup.create("five_zone").vehicle.calibration.to_pwm(0.0)))
    straight = np.isclose(pwm, centre)
    assert 0.2 < straight.mean() < 0.95  # the network's frames, and the expert's elsewhere
    assert np.isfinite(expert).all() and np.abs(expert).max() > 30  # the label of every pose, turns included
    assert np.abs(expert[straight]).max() > 5  # where the network drove straight, the expert would have steered


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    ck = tmp_path_factory.mktemp("ck")
    for n in ["mcn", *get_tasks().servants()]:
        save_checkpoint(build_model(n), ck / f"{n}.safetensors")
    return ck


def _cfg(data, *extra):
    return validate(compose("train", ["model=srn_zone1", f"paths.data_dir={data}", "+data.sim.frame_rate=5",
                                      "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                                      f"data.track=[{SMALL}]", "data.randomize=false", "trainer.target=expert",
                                      "trainer.progress=false", *extra]))


def test_pilot_laps_are_recorded_once_per_checkpoint_set_and_join_the_base_laps(tmp_path, checkpoints, caplog):
    caplog.set_level("INFO", logger="hmt_core.train")
    data = tmp_path / "data"
    cfg = _cfg(data, f"data.pilot_laps.checkpoints={checkpoints}", "data.pilot_laps.tracks=1")
    files = train_data.frames_files(cfg.data, data, progress=False)
    model = {"name": "srn_zone1", "role": "servant"}
    plain = train_data.split(_cfg(data), files, model)[0]
    train, val, test = train_data.split(cfg, files, model)
    pilot = train[len(plain):]
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("pilot laps gen_s3_000 ")]
    assert len(said) == 2 and all("the expert drove" in m and "takeovers)" in m for m in said), said
    assert train[:len(plain)] == plain and len(pilot) == 2  # the base laps, then 1 lap each way on the first track
    assert not set(pilot) & set(files)  # not the expert's laps: their own dataset folder, never a test lap
    assert {p.parent.parent.name for p in pilot} == {p.parent.parent.name for p in pilot[:1]}
    assert "-pilot" in pilot[0].parent.parent.name and "seed500" in pilot[0].parent.parent.name
    with FramesFile(pilot[0]) as f:
        assert len(f) > 10 and np.isfinite(np.asarray(f.expert_steering)).all()
    stamp = [p.stat().st_mtime_ns for p in pilot]
    train_data._PREPARED.clear()
    assert train_data.split(cfg, files, model)[0][len(plain):] == pilot  # the same laps, not recorded again
    assert [p.stat().st_mtime_ns for p in pilot] == stamp
    # another model than pilot_laps.models trains on its base laps only
    only = _cfg(data, f"data.pilot_laps.checkpoints={checkpoints}", "data.pilot_laps.tracks=1",
                "data.pilot_laps.models=[srn_zone3]")
    assert train_data.split(only, files, model)[0] == plain


@pytest.mark.parametrize("extra, message", [
    (["trainer.target=steering"], "data.pilot_laps: their recorded steering is the network's own command; train "
                                  "on the expert's (trainer.target=expert)"),
    (["data.pilot_laps.tracks=3"], "data.pilot_laps.tracks: must be a number of training tracks in 1..2 (null: all), "
                                   "got 3"),
    (["data.pilot_laps.laps_per_direction=0"], "data.pilot_laps.laps_per_direction: must be >= 1, got 0"),
])
def test_bad_pilot_laps_are_one_line_before_any_recording(tmp_path, checkpoints, extra, message):
    data = tmp_path / "data"
    cfg = _cfg(data, f"data.pilot_laps.checkpoints={checkpoints}", *extra)
    with pytest.raises(ConfigError) as e:
        train_data.pilot_laps(cfg, {"name": "srn_zone1", "role": "servant"})
    assert str(e.value) == message
    assert not list(data.glob("sim/*-pilot*"))


def test_a_missing_checkpoint_folder_is_one_line(tmp_path):
    cfg = _cfg(tmp_path / "data", f"data.pilot_laps.checkpoints={tmp_path / 'nowhere'}")
    with pytest.raises(ConfigError, match="data.pilot_laps.checkpoints: no such folder"):
        train_data.pilot_laps(cfg, {"name": "srn_zone1", "role": "servant"})


def _demo(tmp_path, *extra):
    return compose("demo", [f"paths.data_dir={tmp_path / 'data'}", f"paths.output_dir={tmp_path / 'runs'}",
                            f"out_dir={tmp_path / 'runs' / 'demo'}", "+data.sim.frame_rate=5", f"data.track=[{SMALL}]",
                            "+data.randomize=false", "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                            "schedule.models.srn_zone1.base_laps=2", "schedule.models.srn_zone1.epochs=1",
                            "+trainer.limit_batches=2", "+trainer.target=expert", "trainer.progress=false",
                            "tracking.enabled=false", "dagger=1", *extra])


def test_the_demo_s_dagger_round_keeps_round_0_and_trains_the_listed_models_again(tmp_path, checkpoints):
    cfg = _demo(tmp_path, "+data.pilot_laps.models=[srn_zone1]", "+data.pilot_laps.tracks=1", "task_filter=auto",
                "data.val_laps_per_direction=1", "+dagger_trainer.ema_epochs=1",
                "reuse_models=true")  # reuse: not round 0's own checkpoint, which the round is to replace
    out = tmp_path / "runs" / "demo"
    (out / "checkpoints").mkdir(parents=True)
    for p in checkpoints.glob("*.safetensors"):
        (out / "checkpoints" / p.name).write_bytes(p.read_bytes())
    before = {p.name: p.read_bytes() for p in (out / "checkpoints").iterdir()}
    res = demo_app.dagger_round(cfg, out, None, 1)
    assert set(res) == {"srn_zone1"} and res["srn_zone1"]["model"] == "srn_zone1"
    round0 = {p.name: p.read_bytes() for p in (out / "checkpoints-round0").iterdir()}
    fit = round0.pop("task_filter.json")  # round 0 drove with the filter fitted on the validation laps
    assert b'"chosen"' in fit and b'"laps"' in fit
    assert round0 == before  # the first round's checkpoints, every one, as they were
    now = {p.name: p.read_bytes() for p in (out / "checkpoints").iterdir()}
    assert now["srn_zone1.safetensors"] != before["srn_zone1.safetensors"]  # trained again
    assert {k: v for k, v in now.items() if k != "srn_zone1.safetensors"} == \
        {k: v for k, v in before.items() if k != "srn_zone1.safetensors"}
    pilot = [p for p in res["srn_zone1"]["train_laps"] if "-pilot" in p]
    assert len(pilot) == 2 and len(res["srn_zone1"]["train_laps"]) == 4  # its 2 base laps and 1 driven lap each way
    config = read_checkpoint_meta(out / "checkpoints" / "srn_zone1.safetensors")["config"]
    assert config["trainer"]["ema_epochs"] == 1  # dagger_trainer's keys reach the round's training
    # run again with reuse_models: round 0 and round 1's model are kept, nothing is trained
    assert demo_app.dagger_round(cfg, out, None, 1)["srn_zone1"].get("reused") is True
    assert (out / "checkpoints" / "srn_zone1.safetensors").read_bytes() == now["srn_zone1.safetensors"]
    # round 2: round 1's result drives its own laps; the model trains on both rounds' laps
    first = now["srn_zone1.safetensors"]
    res2 = demo_app.dagger_round(cfg, out, None, 2)
    assert (out / "checkpoints-round1" / "srn_zone1.safetensors").read_bytes() == first
    pilot2 = [p for p in res2["srn_zone1"]["train_laps"] if "-pilot" in p]
    assert pilot2[:2] == pilot and len(pilot2) == 4 and len({str(p).split("/frames/")[0] for p in pilot2}) == 2


def test_the_demo_s_dagger_round_needs_the_models_to_train_again(tmp_path):
    with pytest.raises(ConfigError, match="dagger: needs data.pilot_laps.models"):
        demo_app.dagger_round(_demo(tmp_path), tmp_path / "out", None)
    for bad in ("true", "-1"):
        with pytest.raises(ConfigError, match="dagger: must be a number of DAgger rounds >= 0"):
            demo_app.dagger_rounds(_demo(tmp_path, f"dagger={bad}"))


def test_a_list_of_checkpoint_folders_drives_one_set_of_laps_each(tmp_path, checkpoints):
    """DAgger's rounds: each folder's hierarchy drives its own laps (its own dataset folder), and all join."""
    other = tmp_path / "round1"
    other.mkdir()
    for p in checkpoints.glob("*.safetensors"):
        (other / p.name).write_bytes(p.read_bytes())
    save_checkpoint(randomize_head(build_model("srn_zone1"), seed=1), other / "srn_zone1.safetensors")  # round 1's
    data = tmp_path / "data"
    one = train_data.pilot_laps(_cfg(data, f"data.pilot_laps.checkpoints={checkpoints}", "data.pilot_laps.tracks=1"))
    both = train_data.pilot_laps(_cfg(data, f"data.pilot_laps.checkpoints=[{checkpoints},{other}]",
                                      "data.pilot_laps.tracks=1"))
    assert both[:2] == one and len(both) == 4
    assert len({p.parent.parent for p in both}) == 2  # one dataset folder per checkpoint set
