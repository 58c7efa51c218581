"""``torch.distributed`` set-up shared by training (DDP) and sharded dense matching.

Processes come from ``torchrun`` (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` /
``MASTER_PORT`` in the environment) or from a caller that launches its own and passes
``world_size`` / ``rank`` (with ``MASTER_ADDR`` / ``MASTER_PORT`` set, as ``env://`` needs).
The backend is nccl on CUDA and gloo on CPU; a process group that the caller already initialised
is used as it is.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist


@dataclass
class DistInfo:
    """This process's place in the group, and whether :func:`setup` created the group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    initialized_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def close(self) -> None:
        """Destroy the process group if :func:`setup` created it."""
        if self.initialized_here and dist.is_initialized():
            dist.destroy_process_group()
            self.initialized_here = False


def setup(device_pref: str | None = "auto", timeout_min: float = 30, world_size: int | None = None,
          rank: int | None = None) -> DistInfo:
    """This process's :class:`DistInfo`; initialises the process group when there are several.

    Args:
        device_pref: "auto" (CUDA when available), "cuda" or "cpu" (None = "auto").
        timeout_min: collective timeout of a group created here.
        world_size, rank: override torchrun's ``WORLD_SIZE`` / ``RANK``.
    """
    if dist.is_initialized():
        world = dist.get_world_size() if world_size is None else int(world_size)
        rank = dist.get_rank() if rank is None else int(rank)
    else:
        world = int(os.environ.get("WORLD_SIZE", "1")) if world_size is None else int(world_size)
        rank = int(os.environ.get("RANK", "0")) if rank is None else int(rank)
    if not 0 <= rank < max(world, 1):
        raise ValueError(f"rank {rank} is outside world_size {world}")
    local_rank = int(os.environ.get("LOCAL_RANK", rank if world_size is not None else 0))
    pref = device_pref or "auto"
    use_cuda = torch.cuda.is_available() if pref == "auto" else str(pref).startswith("cuda")
    if use_cuda:
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    info = DistInfo(rank, world, local_rank, device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo", world_size=world, rank=rank,
                                timeout=timedelta(minutes=timeout_min))
        info.initialized_here = True
    return info


def broadcast(obj: Any, info: DistInfo) -> Any:
    """Rank 0's ``obj`` on every rank (pickled; a no-op in a single process)."""
    if not info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather(obj: Any, info: DistInfo) -> list[Any] | None:
    """Every rank's ``obj`` on rank 0 (in rank order), None elsewhere."""
    if not info.enabled:
        return [obj]
    out: list[Any] | None = [None] * info.world_size if info.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out
