"""Data-parallel training through torch.distributed.

Two ways in, one code path:

- ``torchrun --nproc_per_node=N -m hmt_core.train model=...``: torchrun sets RANK, WORLD_SIZE,
  LOCAL_RANK, MASTER_ADDR and MASTER_PORT; every process runs the same Hydra app.
- ``python -m hmt_core.train trainer.nproc=N``: `spawn_local` starts N processes on this machine
  itself (torch.multiprocessing) with the same variables.

The backend is gloo on CPU and NCCL on GPUs (``trainer.backend=auto``). Every rank builds the same
model from the same seed (rank 0's weights are broadcast anyway), reads its own shard of every
epoch's shuffled order (`DistributedSampler`), and gradients are averaged with one all-reduce per
step; only rank 0 logs to MLflow and writes checkpoints.
"""
from __future__ import annotations

import json
import os
import socket
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from omegaconf import OmegaConf


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def env_info() -> DistInfo:
    """The process's place in a data-parallel job from torchrun's environment (1 process without)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    return DistInfo(rank, world, local_rank, local_world)


def in_distributed_env() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def setup(info: DistInfo, backend: str = "auto", device: torch.device | None = None) -> bool:
    """Initialize the process group if this is a multi-process job and none exists. Returns True when
    this call created it (the caller then destroys it with `teardown`)."""
    if not info.active or (dist.is_available() and dist.is_initialized()):
        return False
    if backend == "auto":
        backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, rank=info.rank, world_size=info.world)
    return True


def teardown(created: bool) -> None:
    if created and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_params(model: torch.nn.Module) -> None:
    if dist.is_initialized() and dist.get_world_size() > 1:
        for t in list(model.parameters()) + list(model.buffers()):
            dist.broadcast(t.data, src=0)


def average_gradients(params: list[torch.nn.Parameter]) -> None:
    """All-reduce the gradients (one flat buffer) and divide by the world size."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    i = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[i:i + n].view_as(g))
        i += n


def all_sum(values: list[float], device: torch.device | str = "cpu") -> list[float]:
    """Element-wise sum of a list of numbers over all ranks (identity in one process)."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def barrier() -> None:
    if dist.is_initialized() and dist.get_world_size() > 1:
        dist.barrier()


def broadcast_object(obj, src: int = 0):
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, fn: Callable, world: int, port: int, cfg_json: str, result_path: str) -> None:
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": str(world)})
    result = fn(OmegaConf.create(json.loads(cfg_json)))
    if rank == 0:
        Path(result_path).write_text(json.dumps(result, default=str))


def spawn_local(fn: Callable[[Any], dict], cfg, nproc: int) -> dict:
    """Run `fn(cfg)` in `nproc` local processes with the process-group variables set; returns rank 0's
    result. `fn` (`hmt_core.train.run_training`) must be a module-level function: the processes are
    spawned, so they unpickle it by name."""
    cfg_json = json.dumps(OmegaConf.to_container(cfg, resolve=True))
    with tempfile.TemporaryDirectory(prefix="hmt-ddp-") as tmp:
        result_path = str(Path(tmp) / "result.json")
        mp.spawn(_worker, args=(fn, nproc, _free_port(), cfg_json, result_path), nprocs=nproc, join=True)
        return json.loads(Path(result_path).read_text())
