"""Processes: this rank's place among torchrun's ranks, and the few collectives the loop needs.

torchrun (or any launcher) sets RANK, WORLD_SIZE and LOCAL_RANK; with WORLD_SIZE > 1 the
process group starts here (backend: nccl on CUDA, gloo on CPU, or `--dist-backend`) and each
rank takes `cuda:LOCAL_RANK` on a GPU machine. Without them everything is a no-op on one
process, so the loop has one code path.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as torch_dist

from .config import TrainConfig

__all__ = ["Dist", "seed_everything"]


@dataclass
class Dist:
    """This process's place among the ranks."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False  # this process started the process group (and ends it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, config: TrainConfig) -> Dist:
        from services.mllm_aeb.model import resolve_device

        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world == 1:
            return cls(device=resolve_device(config.device))
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        device = resolve_device(config.device)
        if device.type == "cuda":
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
        backend = config.dist_backend
        if backend == "auto":
            backend = "nccl" if device.type == "cuda" else "gloo"
        owns = not torch_dist.is_initialized()
        if owns:
            torch_dist.init_process_group(backend, rank=rank, world_size=world)
        return cls(rank=rank, world=world, local_rank=local, device=device, owns_group=owns)

    def all_sum(self, values: list[float] | torch.Tensor) -> torch.Tensor:
        """Elementwise sum over ranks (float64)."""
        tensor = torch.as_tensor(values, dtype=torch.float64).to(self.device)
        if self.world > 1:
            torch_dist.all_reduce(tensor)
        return tensor

    def barrier(self) -> None:
        if self.world > 1:
            torch_dist.barrier()

    def close(self) -> None:
        """Wait for every rank, then end the process group if this process started it."""
        self.barrier()
        if self.owns_group and torch_dist.is_initialized():
            torch_dist.destroy_process_group()

    def gather(self, obj: object) -> list:
        if self.world == 1:
            return [obj]
        out: list = [None] * self.world
        torch_dist.all_gather_object(out, obj)
        return out


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
