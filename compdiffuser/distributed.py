"""Data-parallel training under ``torchrun``: the process group, each process's share of a batch, and the
decisions every process must take together.

    torchrun --nproc-per-node 2 -m compdiffuser.train --config configs/pointmaze-medium-stitch.toml

``torchrun`` sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK`` and ``LOCAL_WORLD_SIZE``; without them (or with one
process) training runs as a single process, exactly as before. On the CPU (the default) the process group
uses gloo; with ``--device cuda`` each process trains on the GPU of its local rank (``cuda:LOCAL_RANK``) and
the group uses nccl, which needs one GPU per process (``device_for`` refuses fewer, naming ``--device``).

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

from compdiffuser.runtime import available_cpus, resolve_device

CPU = torch.device("cpu")


def backend_for(device: torch.device) -> str:
    """The process group's backend for processes on ``device``: nccl between GPUs, gloo between CPUs."""
    return "nccl" if device.type == "cuda" else "gloo"


def threads_per_process(local_processes: int) -> int:
    """Torch threads of each of ``local_processes`` training processes sharing this machine's CPUs."""
    return max(1, available_cpus() // local_processes)


def device_for(name: str, local_rank: int, local_world_size: int, cuda_devices: int) -> tuple[torch.device, str]:
    """The device one training process computes on, and the process group's backend.

    ``name``: the ``--device`` setting (``compdiffuser.runtime.resolve_device``'s names). A single process
    takes the device it names. Under ``torchrun`` with several processes on a node, ``cuda`` (or ``auto``
    where there are GPUs) gives each process the GPU of its local rank, and an explicit ``cuda:N`` is refused
    (every process would share one GPU, which nccl does not allow).
    """
    text = str(name).strip().lower()
    if local_world_size <= 1:
        device = resolve_device(text)
        return device, backend_for(device)
    if text == "auto":
        text = "cuda" if cuda_devices else "cpu"
    if text == "cpu":
        return CPU, backend_for(CPU)
    if text.startswith("cuda:"):
        raise ValueError(
            f"--device: expected 'cuda' (each of the {local_world_size} processes on this node takes the GPU of "
            f"its local rank) or 'cpu' under torchrun, got {name!r}"
        )
    if text != "cuda":
        resolve_device(text)  # raises the setting's own error for an unknown name
    if cuda_devices < local_world_size:
        raise ValueError(
            f"--device: 'cuda' with {local_world_size} processes on this node needs {local_world_size} GPUs "
            f"(one per process, as nccl requires), but PyTorch sees {cuda_devices}; use fewer processes "
            "(--nproc-per-node) or --device cpu"
        )
    device = torch.device("cuda", local_rank)
    return device, backend_for(device)


@dataclass(frozen=True)
class DataParallel:
    rank: int = 0
    world_size: int = 1
    local_world_size: int = 1
    device: torch.device = CPU

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs, progress and the exported model."""
        return self.rank == 0

    @property
    def backend(self) -> str:
        return backend_for(self.device)

    @classmethod
    def from_environment(cls, device: str = "cpu") -> DataParallel:
        """The processes ``torchrun`` started (or this one alone), each on its ``device_for`` device."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        local = int(os.environ.get("LOCAL_WORLD_SIZE", str(world_size))) if world_size > 1 else 1
        local_rank = int(os.environ.get("LOCAL_RANK", "0")) if world_size > 1 else 0
        cuda_devices = torch.cuda.device_count() if torch.cuda.is_available() else 0
        placed, backend = device_for(device, local_rank, local, cuda_devices)  # fails before any work
        if world_size <= 1:
            return cls(device=placed)
        if placed.type == "cuda":
            torch.cuda.set_device(placed)
        if not dist.is_initialized():
            dist.init_process_group(backend)
        return cls(dist.get_rank(), dist.get_world_size(), local, placed)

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
        if not self.enabled:
            return module
        return DistributedDataParallel(module, device_ids=[self.device] if self.device.type == "cuda" else None)

    def any(self, flag: bool) -> bool:
        """True in every process when it is true in one (a stop request, a deadline): all stop at one step."""
        if not self.enabled:
            return flag
        value = torch.tensor([1.0 if flag else 0.0], device=self.device)  # nccl reduces GPU tensors only
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def mean(self, value: float) -> float:
        """The mean of a number over the processes (each one's share of the batch has its own loss)."""
        if not self.enabled:
            return value
        tensor = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(tensor)
        return float(tensor.item()) / self.world_size

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier(device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()
