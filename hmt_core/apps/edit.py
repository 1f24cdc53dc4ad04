"""`hmt edit input=<laps> output=<frames dir>`: the post-processing editor (conf/edit.yaml)."""
from __future__ import annotations

from omegaconf import OmegaConf

from hmt_core.config import hydra_app, to_plain
from hmt_core.data.editor import process_folder, zone_table
from hmt_core.errors import ConfigError

from ._common import output_folder


def _lap_line(s: dict) -> str:
    if s["reused"]:
        return f"{s['source']}: reused {s['output']} ({s['frames']} frames)"
    extra = f", writer had died: {s['frames']} committed frames" if s["writer_state"] == "crashed" else ""
    return (f"{s['source']} -> {s['output']}: {s['frames']} frames, {s['direction']}, zones from "
            f"{s['zone_source']}, {s['steering_out_of_range']} pulses out of range{extra}")


@hydra_app("edit")
def main(cfg) -> None:
    for key in ("input", "output"):
        if OmegaConf.is_missing(cfg, key) or cfg[key] in (None, ""):
            raise ConfigError(f"edit: set {key}=... (hmt edit input=LAPS_DIR output=FRAMES_DIR)")
    output_folder("output", cfg.output)
    summaries = process_folder(
        to_plain(cfg.input), str(cfg.output), calibration=to_plain(cfg.calibration), zone_spec=cfg.zone_spec,
        allow_unlabelled=bool(cfg.allow_unlabelled), overwrite=bool(cfg.overwrite), progress=bool(cfg.progress),
        compression=cfg.compression, report=lambda s: print(_lap_line(s), flush=True))
    print()
    print(zone_table(summaries))


if __name__ == "__main__":
    main()
