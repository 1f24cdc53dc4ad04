"""`hmt summary model=<name>`: a model's layers, shapes, parameters and MACs; ``all=true``: the zoo table."""
from __future__ import annotations

from hmt_core.config import hydra_app
from hmt_core.models.builder import build_model
from hmt_core.models.summary import summary_table, update_readme, zoo_table


@hydra_app("summary")
def main(cfg) -> None:
    if cfg.get("all"):
        table = zoo_table()
        if cfg.get("readme"):
            update_readme(cfg.readme, table)
        print(table)
        return
    print(summary_table(build_model(cfg.model)))


if __name__ == "__main__":
    main()
