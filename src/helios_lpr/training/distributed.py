"""torchrun / DistributedDataParallel glue: gloo on CPU, nccl on CUDA.

Launch: `torchrun --no-python --nproc_per_node=2 helios train --data ROOT --out RUN`. Each rank
embeds and re-forwards its share of every global batch; the multistage step gathers the embeddings
so the loss sees the whole batch (see multistage.py).
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def current() -> DistInfo:
    """Rank and world size of an initialised process group (single process otherwise)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(
            dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
        )
    return DistInfo()


def init_from_env(device_type: str = "cpu") -> DistInfo:
    """Join the process group torchrun describes in the environment (no-op if WORLD_SIZE <= 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 or (dist.is_available() and dist.is_initialized()):
        return current()
    backend = "nccl" if device_type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    info = current()
    if device_type == "cuda":
        torch.cuda.set_device(info.local_rank)
    return info


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def share(indices: list[int], info: DistInfo) -> list[int]:
    """This rank's contiguous share of a global batch (rank order = global order)."""
    parts = np.array_split(np.asarray(indices, dtype=np.int64), info.world_size)
    return [int(i) for i in parts[info.rank]]


def wrap(model: nn.Module, device: torch.device, info: DistInfo) -> nn.Module:
    """DDP wrapper when distributed. Buffers are not synchronised in forward (each rank's BN sees
    its own chunks); `average_buffers` makes them equal after every step."""
    if not info.enabled:
        return model
    ids = [device.index] if device.type == "cuda" else None
    params = inspect.signature(nn.parallel.DistributedDataParallel).parameters
    no_buffer_sync = (
        {"forward_sync_buffers": False}
        if "forward_sync_buffers" in params
        else {"broadcast_buffers": False}
    )
    return nn.parallel.DistributedDataParallel(model, device_ids=ids, **no_buffer_sync)


def average_buffers(model: nn.Module, info: DistInfo) -> None:
    """Mean of every floating-point buffer (BN running statistics) over the ranks."""
    if not info.enabled:
        return
    for buffer in model.buffers():
        if buffer.is_floating_point():
            dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
            buffer.div_(info.world_size)


def any_rank(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True on every rank if `flag` is true on any rank (e.g. one rank ran out of time)."""
    if not info.enabled:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)
