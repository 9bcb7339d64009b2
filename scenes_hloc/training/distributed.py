"""torch.distributed under torchrun: gloo on CPU, nccl on GPU; a single process otherwise."""
import os

import torch
import torch.distributed as dist

from ..models import default_device


def setup(device=None):
    """Join the process group torchrun describes (if any); returns (rank, world_size, device)."""
    world_size = int(os.environ.get("WORLD_SIZE", 1))
    if world_size > 1 and not dist.is_initialized():
        device = default_device(device)
        if device.type == "cuda":
            local_rank = int(os.environ.get("LOCAL_RANK", 0))
            torch.cuda.set_device(local_rank)
            device = torch.device("cuda", local_rank)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return dist.get_rank(), world_size, device
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), default_device(device)
    return 0, 1, default_device(device)


def barrier():
    if dist.is_initialized():
        dist.barrier()


def is_main():
    return not dist.is_initialized() or dist.get_rank() == 0


def cleanup():
    if dist.is_initialized():
        dist.destroy_process_group()
