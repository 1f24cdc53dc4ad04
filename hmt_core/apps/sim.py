"""`python -m hmt_core.sim`: record expert laps both ways into hmt-lap files (conf/sim.yaml);
`hmt sim generate ...`: write procedural tracks (conf/sim_generate.yaml, docs/tracks.md)."""
from __future__ import annotations

import sys

from omegaconf import DictConfig, ListConfig, OmegaConf

from hmt_core.config import hydra_app
from hmt_core.drive.record import record_laps
from hmt_core.errors import ConfigError
from hmt_core.sim.generate import GenParams, generate_tracks
from hmt_core.tasks import DIRECTIONS

from ._common import output_folder

SUBCOMMANDS = ("generate",)


def main() -> None:
    """`hmt sim [key=value ...]` records laps; `hmt sim generate [key=value ...]` writes tracks."""
    if len(sys.argv) > 1 and sys.argv[1] == "generate":
        sys.argv = [f"{sys.argv[0]} generate", *sys.argv[2:]]
        return generate()
    return record()


def _plain(v):
    return OmegaConf.to_container(v, resolve=True) if isinstance(v, (DictConfig, ListConfig)) else v


@hydra_app("sim_generate")
def generate(cfg: DictConfig) -> None:
    output_folder("out", cfg.out)
    params = GenParams(lane_width=_plain(cfg.lane_width), min_radius=float(cfg.min_radius),
                       max_radius=float(cfg.max_radius), straight=_plain(cfg.straight), pieces=_plain(cfg.pieces),
                       cone_spacing=float(cfg.cone_spacing), cone_radius=float(cfg.cone_radius),
                       max_tries=int(cfg.max_tries), ranges=_plain(cfg.ranges) or {})
    rep: list = []
    paths = generate_tracks(int(cfg.n), int(cfg.seed), str(cfg.out), params, vehicle=str(cfg.vehicle),
                            prefix=str(cfg.prefix), overwrite=bool(cfg.overwrite), tasks=_plain(cfg.tasks),
                            report=rep)
    if cfg.progress:
        for path, r in zip(paths, rep):
            print(f"  {path}: {r['pieces']} pieces, {r['length']:.1f} m, lane {r['lane_width']:g} m "
                  f"({r['tries']} tries)")
    print(f"{len(paths)} tracks in {cfg.out} (seed {int(cfg.seed)}), each checked by the track validator")


@hydra_app("sim")
def record(cfg: DictConfig) -> None:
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
