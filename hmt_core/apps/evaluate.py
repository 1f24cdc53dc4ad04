"""`hmt evaluate checkpoints=<folder>`: offline scores, closed loop and the report (conf/evaluate.yaml);
with ``tracks=[...]`` the held-out-track benchmark instead (`hmt_core.evaluate.tracks`, docs/tracks.md)."""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.evaluate import evaluate, format_summary
from hmt_core.evaluate.tracks import benchmark_tracks

from ._common import output_folder


@hydra_app("evaluate", forwards=("data", "trainer"))
def main(cfg: DictConfig) -> None:
    if cfg.out_dir:
        output_folder("out_dir", cfg.out_dir)
    if cfg.get("tracks") is not None:
        out = Path(str(cfg.out_dir)) if cfg.out_dir else Path(str(cfg.checkpoints)).parent / "report" / "tracks"
        res = benchmark_tracks(cfg, out)
        print(res["table"])
        print(f"held-out-track benchmark: {out / 'tracks.md'}")
        return
    res = evaluate(cfg)
    print(format_summary(res))


if __name__ == "__main__":
    main()
