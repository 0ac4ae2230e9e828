"""Small DDP helpers: process-group setup from the torchrun environment,
rank queries, and exact (non-padding) sharding for evaluation.

Launch: ``torchrun --standalone --nproc_per_node=G -m grt train ...``.  torchrun
sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``;
:func:`setup` reads them and initialises NCCL (CUDA) or gloo (CPU).  Without
them everything runs single-process and every helper degrades to a no-op.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator, Optional

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "setup", "cleanup", "is_initialized", "rank", "world_size", "is_main", "barrier", "ShardSampler", "broadcast_object"]


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def is_initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_initialized() else 0


def world_size() -> int:
    return dist.get_world_size() if is_initialized() else 1


def is_main() -> bool:
    return rank() == 0


def barrier() -> None:
    if is_initialized() and world_size() > 1:
        dist.barrier()


def setup(device_type: str) -> DistInfo:
    """Join the process group described by the torchrun environment (if any).

    ``device_type``: ``"cuda"`` picks NCCL and binds this process to GPU
    ``LOCAL_RANK``; ``"cpu"`` picks gloo.  If a group is already initialised
    (e.g. by a test harness), it is used as is.
    """
    if is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", dist.get_rank())), False)
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws <= 1:
        return DistInfo()
    r = int(os.environ["RANK"])
    lr = int(os.environ.get("LOCAL_RANK", r))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if device_type == "cuda":
        torch.cuda.set_device(lr)
    dist.init_process_group(backend=backend, rank=r, world_size=ws)
    return DistInfo(r, ws, lr, True)


def cleanup(info: DistInfo) -> None:
    if info.initialized_here and is_initialized():
        dist.destroy_process_group()


def broadcast_object(obj, src: int = 0):
    """Send a picklable object from ``src`` to every rank (identity when single-process)."""
    if not (is_initialized() and world_size() > 1):
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


class ShardSampler(torch.utils.data.Sampler):
    """Deterministic evaluation sharding: rank ``r`` of ``W`` gets items
    ``r, r + W, r + 2W, ...`` in order, with NO padding or duplication (unlike
    ``DistributedSampler``), so summing per-rank confusion matrices counts
    every point of the split exactly once."""

    def __init__(self, length: int, rank: Optional[int] = None, world_size_: Optional[int] = None):
        self.length = int(length)
        self.rank = globals()["rank"]() if rank is None else int(rank)
        self.world = world_size() if world_size_ is None else int(world_size_)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.length, self.world))

    def __len__(self) -> int:
        return len(range(self.rank, self.length, self.world))
