"""The torchrun side of training: process group, equal shares of a batch, and numbers every rank agrees on.

Under ``torchrun`` the trainer (:func:`editfollower.training.train.train`) runs once per rank; these helpers are all it
needs from ``torch.distributed``. With one process every function is a no-op, so the same code trains alone.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.distributed as dist

from editfollower.core.errors import EditFollowerError


def init_distributed(device: torch.device) -> tuple[int, int, torch.device]:
    """(rank, world size, this rank's device); initialises the process group once when launched by torchrun.

    gloo on CPU, nccl on CUDA, where each rank takes ``cuda:LOCAL_RANK``.
    """
    initialized = dist.is_available() and dist.is_initialized()
    world = dist.get_world_size() if initialized else int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    if not dist.is_available():
        raise EditFollowerError(f"WORLD_SIZE={world} is set, but this torch build has no torch.distributed")
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if local >= torch.cuda.device_count():
            raise EditFollowerError(
                f"rank with LOCAL_RANK={local} has no GPU: torch sees {torch.cuda.device_count()}; "
                "start at most that many processes per node"
            )
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not initialized:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), device


def shard(index: torch.Tensor, rank: int, world: int) -> torch.Tensor:
    """This rank's share of a global batch ``index`` (N,): every ``world``-th entry from ``rank`` on, after
    dropping the last ``N % world`` so every rank gets the same count (then the DDP average is the batch mean)."""
    usable = len(index) - len(index) % world
    return index[:usable][rank::world]


def broadcast_object(value: Any, world: int) -> Any:
    """Rank 0's ``value`` on every rank."""
    if world == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def agree(values: list[float], world: int, device: torch.device) -> list[float]:
    """Sum ``values`` over ranks, then hand every rank rank 0's result, so that decisions taken on them are
    bit-identical everywhere (float64; a no-op with one process)."""
    if world == 1:
        return list(values)
    comm = device if device.type == "cuda" else torch.device("cpu")
    tensor = torch.tensor(values, dtype=torch.float64, device=comm)
    dist.all_reduce(tensor)
    dist.broadcast(tensor, src=0)
    return tensor.tolist()
