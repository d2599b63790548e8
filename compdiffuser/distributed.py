"""Data-parallel training under ``torchrun``: the process group, each process's share of a batch, and the
decisions every process must take together.

    torchrun --nproc-per-node 2 -m compdiffuser.train --config configs/pointmaze-medium-stitch.toml

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_WORLD_SIZE``; without them (or with one process)
training runs as a single process, exactly as before. The trainer keeps its tensors on the CPU, so the
process group uses gloo (nccl needs the model on a GPU, which this trainer does not place it on).

Every process draws the same whole batch from the same generators (indices, noise levels, noise,
conditions: cheap next to the network) and runs the network on its own equal share of the rows;
DistributedDataParallel averages the shares' gradients, which is the whole batch's gradient. So the global
batch is the config's, a 2-process run follows the single-process run's draws step for step, and a resumed
run continues exactly: the checkpoint (written by rank 0 only) holds the generators, which are the same in
every process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class DataParallel:
    rank: int = 0
    world_size: int = 1
    local_world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs, progress and the exported model."""
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> DataParallel:
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls()
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        local = int(os.environ.get("LOCAL_WORLD_SIZE", str(world_size)))
        return cls(dist.get_rank(), dist.get_world_size(), local)

    def share(self, batch_size: int, field: str) -> slice:
        """This process's rows of a global batch."""
        if batch_size % self.world_size:
            raise SystemExit(
                f"{field}: expected a batch size divisible by the {self.world_size} training processes, "
                f"got {batch_size}"
            )
        per = batch_size // self.world_size
        return slice(self.rank * per, (self.rank + 1) * per)

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """The module to train through: DistributedDataParallel around it, or the module itself."""
        return DistributedDataParallel(module) if self.enabled else module

    def any(self, flag: bool) -> bool:
        """True in every process when it is true in one (a stop request, a deadline): all stop at one step."""
        if not self.enabled:
            return flag
        value = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def mean(self, value: float) -> float:
        """The mean of a number over the processes (each one's share of the batch has its own loss)."""
        if not self.enabled:
            return value
        tensor = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(tensor)
        return float(tensor.item()) / self.world_size

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()
