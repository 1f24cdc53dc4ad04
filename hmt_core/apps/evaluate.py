"""`hmt evaluate checkpoints=<folder>`: offline scores, closed loop and the report (conf/evaluate.yaml)."""
from __future__ import annotations

from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.evaluate import evaluate, format_summary

from ._common import output_folder


@hydra_app("evaluate", forwards=("data", "trainer"))
def main(cfg: DictConfig) -> None:
    if cfg.out_dir:
        output_folder("out_dir", cfg.out_dir)
    res = evaluate(cfg)
    print(format_summary(res))


if __name__ == "__main__":
    main()
