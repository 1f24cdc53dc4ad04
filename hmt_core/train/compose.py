"""The configs a study composes for its steps (the demo, the data-efficiency study): a training config
per model (`train_config`), and any other app's config with nodes of the study's in it (`compose_with`).

The study's nodes (its YAML, its experiment bundle and its command line, as Hydra composed them) are
resolved in the study and merged into the step's config as nodes; nothing goes back through Hydra's
override grammar.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict

from hmt_core.config import compose, to_plain
from hmt_core.config.schema import validate


def merge_nodes(cfg: DictConfig, nodes: Mapping[str, Any]) -> DictConfig:
    """Merge each of `nodes` (a top-level key each; plain values or OmegaConf nodes, resolved first) into
    `cfg`, in order, in place: a mapping is merged key by key into the node of the same key (the keys
    that node lacks are added), anything else (a value, a list, None) replaces it. Returns `cfg`."""
    with open_dict(cfg):
        for key, value in nodes.items():
            value = to_plain(value)
            if isinstance(value, Mapping) and isinstance(cfg.get(key), DictConfig):
                cfg[key] = OmegaConf.merge(cfg[key], value)
            else:
                cfg[key] = value
    return cfg


def compose_with(config_name: str, overrides: list[str] | None = None, **nodes: Any) -> DictConfig:
    """`compose(config_name, overrides)` with `nodes` merged in (`merge_nodes`)."""
    return merge_nodes(compose(config_name, overrides or []), nodes)


def study_paths(study: DictConfig) -> dict[str, Any]:
    """The data and output folders of a study, as the ``paths`` node of a step's config."""
    return {"data_dir": study.paths.data_dir, "output_dir": study.paths.output_dir}


def train_config(study: DictConfig, model: str, run_dir: str | Path | None = None, **extra: Any) -> DictConfig:
    """The training config of `model` in `study`: ``compose("train", ["model=<model>"])`` with the study's
    seed, data and output folders and tracking switch, `run_dir` as ``paths.run_dir`` (None: the train
    config's), the study's ``data`` and ``trainer`` nodes merged in and its ``schedule`` whole; then
    `extra`, merged last (`merge_nodes`: ``tracking={"run_name": ...}``, ``data={"base_laps": 4}``).
    Checked against the training schemas and resolved (`validate`), as `train` checks it."""
    paths = study_paths(study)
    if run_dir is not None:
        paths["run_dir"] = str(run_dir)
    nodes: dict[str, Any] = {"paths": paths, "seed": study.seed, "tracking": {"enabled": study.tracking.enabled},
                             "data": study.data, "trainer": study.get("trainer") or {}}
    if study.get("schedule") is not None:
        nodes["schedule"] = study.schedule
    cfg = compose_with("train", [f"model={model}"], **nodes)
    return validate(merge_nodes(cfg, extra))
