"""`python -m hmt_core.sim`: record expert laps both ways into hmt-lap files (conf/sim.yaml)."""
from __future__ import annotations

from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.drive.record import record_laps
from hmt_core.errors import ConfigError
from hmt_core.tasks import DIRECTIONS

from ._common import output_folder


@hydra_app("sim")
def main(cfg: DictConfig) -> None:
    dirs = tuple(str(d) for d in cfg.directions)
    bad = [d for d in dirs if d not in DIRECTIONS]
    if bad or not dirs:
        raise ConfigError(f"directions must be a list of cw / ccw, got {list(cfg.directions)}")
    if int(cfg.laps) < 1:
        raise ConfigError(f"laps must be >= 1, got {cfg.laps}")
    output_folder("out_dir", cfg.out_dir)
    rep: dict = {}
    paths = record_laps(str(cfg.out_dir), int(cfg.laps), track=str(cfg.track), seed=int(cfg.seed),
                        frame_rate=cfg.frame_rate, randomize=bool(cfg.randomize), directions=dirs,
                        vehicle=str(cfg.vehicle), camera=str(cfg.camera), progress=bool(cfg.progress), report=rep)
    new = sum(d.get("recorded", 0) for d in rep["directions"].values())
    print(f"{len(paths)} lap files in {cfg.out_dir} ({new} recorded now, {len(paths) - new} reused)")
    for d, r in rep["directions"].items():
        if r.get("recorded"):
            print(f"  {d}: {r['frames']} frames in {r['seconds']:.1f} s = {r['frames_per_s']:.0f} frames/s; "
                  f"expert moved {r['cones_moved']} cones, {r['off_track_events']} off-track events")
    if rep["frames"]:
        print(f"recorded {rep['frames']} frames at {rep['frames_per_s']:.0f} frames/s (rendering + logging)")
    if cfg.profile:
        for table in rep.get("profile_report", {}).values():
            print(table)


if __name__ == "__main__":
    main()
