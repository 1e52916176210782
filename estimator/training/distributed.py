"""torchrun / DistributedDataParallel set-up: rank and world from the environment, one device per rank."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from opformer_mf.devices import resolve_device
import torch.distributed as dist

__all__ = ["DistInfo", "all_gather_objects", "setup_distributed"]


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_arg: str) -> tuple[DistInfo, torch.device]:
    env = os.environ
    info = DistInfo()
    if "RANK" in env and "WORLD_SIZE" in env:
        info = DistInfo(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", 0)), True)
    want = resolve_device(device_arg)
    if want.type == "cuda":
        device = torch.device("cuda", info.local_rank if info.enabled else (want.index or 0))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if info.enabled:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, rank=info.rank, world_size=info.world)
        if device.type == "cpu":
            local = int(env.get("LOCAL_WORLD_SIZE", info.world))
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(local, 1)))
    return info, device


def all_gather_objects(info: DistInfo, obj: Any) -> list[Any]:
    if not info.enabled or info.world == 1:
        return [obj]
    out: list[Any] = [None] * info.world
    dist.all_gather_object(out, obj)
    return out

