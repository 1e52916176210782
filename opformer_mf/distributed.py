"""Ranks of a ``torchrun`` launch, for training and for ``bop run``: the process group and one device per rank.

Without ``WORLD_SIZE`` > 1 in the environment everything is one process and no process group is made. Under
``torchrun --nproc-per-node=N`` (one host) or ``torchrun --nnodes=M --rdzv-endpoint=HOST:PORT ...`` (several hosts),
the group uses NCCL when the run is on CUDA and gloo on the CPU; each rank takes ``cuda:LOCAL_RANK``.
"""

from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass
from typing import Any, Sequence, TypeVar

__all__ = ["Ranks", "init_ranks", "rank_device"]

log = logging.getLogger(__name__)
T = TypeVar("T")


def rank_device(device: str, local_rank: int = 0, world: int = 1) -> str:
    """This rank's device: ``opformer_mf.devices.resolve_device`` of ``device``, where under several ranks a bare
    "cuda" (or "auto" on a GPU host) becomes ``cuda:LOCAL_RANK``."""
    from opformer_mf.devices import resolve_device

    dev = resolve_device(device)
    if dev.type == "cuda" and dev.index is None and world > 1:
        return f"cuda:{local_rank}"
    return str(dev)


@dataclass
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None  # None: single process
    owns_group: bool = False  # this object created the process group (and destroys it in close)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """A process group exists (a torchrun launch), even of one rank."""
        return self.backend is not None

    def shard(self, items: Sequence[T]) -> list[T]:
        """This rank's share of ``items``: every world-th item from its rank (the order is kept)."""
        return list(items[self.rank :: self.world])

    def barrier(self) -> None:
        if self.backend is None:
            return
        import torch.distributed as tdist

        if self.backend == "nccl":
            tdist.barrier(device_ids=[self.local_rank])
        else:
            tdist.barrier()

    def all_gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` for one process."""
        if self.backend is None or self.world == 1:
            return [obj]
        import torch.distributed as tdist

        out: list[Any] = [None] * self.world
        tdist.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group:
            import torch.distributed as tdist

            tdist.destroy_process_group()
            self.owns_group = False


def init_ranks(device: str, timeout_s: float | None = None) -> Ranks:
    """The process group of a torchrun launch (created here unless the caller made one), else a single rank.

    NCCL ranks get their CUDA device set; gloo ranks on one host share its cores (torch threads = cores / local
    ranks), so that N processes do not each start one thread per core.
    """
    import torch
    import torch.distributed as tdist

    if tdist.is_available() and tdist.is_initialized():
        return Ranks(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)),
                     tdist.get_backend(), owns_group=False)  # fmt: skip
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return Ranks()
    world = int(os.environ["WORLD_SIZE"])
    if not tdist.is_available():
        raise RuntimeError("WORLD_SIZE is set but this torch build has no torch.distributed")
    local = int(os.environ.get("LOCAL_RANK", 0))
    dev = rank_device(device, local, world)
    backend = "nccl" if dev.startswith("cuda") else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(torch.device(dev))
    else:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(int(os.environ.get("LOCAL_WORLD_SIZE", world)), 1)))
    kw = {} if timeout_s is None else {"timeout": datetime.timedelta(seconds=float(timeout_s))}
    tdist.init_process_group(backend, **kw)
    r = Ranks(tdist.get_rank(), tdist.get_world_size(), local, backend, owns_group=True)
    log.info("rank %d of %d (%s, %s)", r.rank, r.world, backend, dev)
    return r
