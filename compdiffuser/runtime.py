"""Process-wide helpers that are not about training or planning: the CPUs this process may use, the
planning-thread warning, and the inference-only shortcuts of the networks. Imports nothing heavy: PyTorch
only when a warning has to ask it for its thread count."""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass

log = logging.getLogger("compdiffuser.planner")


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, e.g. a container's cpuset), at least 1."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


class _PlanningThreads:
    """Warns once per process when plans run on a second live thread.

    With PyTorch's OpenMP CPU builds every thread that runs a parallel region keeps its own team of worker
    threads. Two teams on a machine with few cores make OpenMP stop spinning at its barriers, and every plan
    got 2-3x slower here (docs/BENCHMARKS.md, "Service overhead"). The server plans on one compute thread;
    library users get this warning instead of a silent slowdown.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []  # threads that planned, as last seen alive
        self.warned = False

    def note(self) -> None:
        if self.warned:
            return
        current = threading.current_thread()
        with self._lock:
            if current in self._threads:
                return
            others = [t for t in self._threads if t.is_alive()]
            self._threads = [*others, current]
            if not others or self.warned or _torch_threads() == 1:
                return
            self.warned = True
        log.warning(
            "planning on thread %r while thread %r, which also planned, is alive: with PyTorch's OpenMP CPU "
            "builds each such thread keeps its own worker team, which can make every plan 2-3x slower on few "
            "cores; plan from one thread (as the server does) or set torch.set_num_threads(1)",
            current.name,
            others[0].name,
        )


PLANNING_THREADS = _PlanningThreads()


@dataclass
class InferenceShortcuts:
    """Ways of computing the same function faster, all on by default; the first two are for inference only
    (training needs what they skip), the layout serves training too (``python -m bench.train_throughput``'s
    "1-D layout" row).

    ``mish``: ``Mish`` in its sigmoid form instead of PyTorch's kernel. ``skip_unused_encoders``: an overlap
    encoder runs only on the rows that use its features (none in GSC, half of a guided batch) instead of on
    every row with the unused ones zeroed afterwards. ``channels_last``: the convolution trunks (U-Net and
    overlap encoders) hold their activations as (batch, channels, 1, length) in channels-last memory and run
    2-D convolutions over them, which oneDNN computes faster on this CPU than PyTorch's 1-D
    convolutions over (batch, channels, length) (``python -m bench.denoiser_parts``); the same weights and the
    same function, to float rounding. ``compiled``: trunks that have an ahead-of-time compiled package
    (``compdiffuser.compiled``) run it; off, they run eager.
    """

    mish: bool = True
    skip_unused_encoders: bool = True
    channels_last: bool = True
    compiled: bool = True


SHORTCUTS = InferenceShortcuts()


@contextlib.contextmanager
def inference_shortcuts(
    mish: bool = True, skip_unused_encoders: bool = True, channels_last: bool = True, compiled: bool = True
) -> Iterator[None]:
    """Run the block with the given shortcuts on or off, for side-by-side timing (``bench.plan_latency``).
    The switch is process-wide (every thread), so it is for benchmarks, not for a serving process."""
    previous = dict(vars(SHORTCUTS))
    vars(SHORTCUTS).update(
        mish=mish, skip_unused_encoders=skip_unused_encoders, channels_last=channels_last, compiled=compiled
    )
    try:
        yield
    finally:
        vars(SHORTCUTS).update(previous)


def matmul_peak(seconds: float = 1.0, size: int = 1024, device: str = "cpu") -> float:
    """This process's fp32 matmul rate (FLOP/s) on its current torch threads (or on a GPU ``device``): square
    ``size`` products for about ``seconds``. Printed beside every latency a user sees, so that figures from
    two machines compare."""
    import time

    import torch

    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    a @ b
    sync()
    count, began = 0, time.perf_counter()
    while time.perf_counter() - began < seconds:
        a @ b
        count += 1
    sync()
    return 2 * size**3 * count / (time.perf_counter() - began)


def machine_line(peak: float, device: str = "cpu") -> str:
    """One line naming the machine's measured compute, for the head of a benchmark's or the demo's table."""
    if str(device).startswith("cuda"):
        import torch

        return f"machine: fp32 matmul peak {peak / 1e9:.1f} GFLOP/s on {torch.cuda.get_device_name(device)} ({device})"
    return (
        f"machine: fp32 matmul peak {peak / 1e9:.1f} GFLOP/s on {_torch_threads()} torch threads "
        f"({available_cpus()} CPUs available)"
    )


DEVICES = ("cpu", "cuda", "auto")  # and "cuda:N"


def resolve_device(name: str):
    """The ``torch.device`` a planner computes on: ``cpu`` (the default everywhere), ``cuda`` / ``cuda:N``
    (refused with a clear error where PyTorch sees no such GPU), or ``auto`` (the first GPU if there is one,
    else the CPU)."""
    import torch

    text = str(name).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        index = int(text[5:]) if ":" in text else 0
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if index >= count:
            raise ValueError(
                f"device: {name!r} asked for, but PyTorch sees {count} CUDA device(s)"
                f"{' (this PyTorch build has no CUDA)' if torch.version.cuda is None else ''}; use 'cpu' or 'auto'"
            )
        return torch.device("cuda", index)
    raise ValueError(f"device: expected 'cpu', 'cuda', 'cuda:N' or 'auto', got {name!r}")
