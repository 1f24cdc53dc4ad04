"""`hmt train model=<name> [key=value ...]`: train one network (conf/train.yaml); ``-m`` sweeps."""
from __future__ import annotations

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.config.schema import command_line_wins
from hmt_core.train import headline_metric, objective_value, train
from hmt_core.train.tracking import get_client


@hydra_app("train", check_schema=True)
def main(cfg: DictConfig):
    command_line_wins(cfg, HydraConfig.get().overrides.task)  # trainer.x=... wins over the schedule entry's
    result = train(cfg)
    if not result:  # a data-parallel rank other than 0
        return None
    value = objective_value(cfg, result)
    if value is not None and result.get("run_id") and cfg.tracking.enabled:
        get_client(str(cfg.tracking.uri)).log_metric(result["run_id"], "objective", value)
    m = result["metrics"]
    key = headline_metric(result["role"])
    print(f"{result['model']}: {key}={m[key]:.4g} params={result['n_params']:,} checkpoint={result['checkpoint']} "
          f"mlflow_run={result['run_id']}")
    return value


if __name__ == "__main__":
    main()
