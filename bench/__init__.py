"""Benchmarks, run as ``python -m bench.<name>``; each prints a table whose last line is the headline."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

from compdiffuser.runtime import matmul_peak

PEAK_SAMPLE_S = 0.5
"""Seconds of each matmul-peak sample taken inside a bench's interleaved rounds (``sample_peak``)."""


def stop_process(process: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM a bench's child process and wait for it; SIGKILL after ``timeout`` seconds."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def write_report(path: Path | None, report: dict) -> None:
    """Write a benchmark's JSON report to ``path`` (``--json``), creating its folder; nothing when None."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")


def models_parser(module: str, doc: str | None, repeats: int) -> argparse.ArgumentParser:
    """The arguments most benches share: ``--models`` (a models root), ``--repeats`` and ``--json``; ``module``
    is the bench's ``__name__`` and ``doc`` its docstring, whose first paragraph describes it."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=(doc or "").split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--repeats", type=int, default=repeats)
    parser.add_argument("--json", type=Path, default=None)
    return parser


def sample_peak(peaks: list[float], device: str = "cpu") -> None:
    """Append one fp32 matmul-peak sample (``PEAK_SAMPLE_S``): benches take one per interleaved round, so that
    the peak a utilisation is set against is measured in the same rounds as what it divides (this VM's speed
    drifts by tens of percent over minutes)."""
    peaks.append(matmul_peak(seconds=PEAK_SAMPLE_S, device=device))


def peak_text(peaks: list[float]) -> str:
    """The samples' median and range, as the benches print them beside the rows set against the median."""
    return (
        f"median {statistics.median(peaks) / 1e9:.1f} GFLOP/s, {min(peaks) / 1e9:.0f}-{max(peaks) / 1e9:.0f} "
        f"over {len(peaks)} samples"
    )


def interleaved(fns: dict, repeats: int, calls: int = 1, peaks: list[float] | None = None) -> dict[str, float]:
    """Median seconds per call of each function over ``repeats`` interleaved rounds of ``calls`` calls each,
    after two warm-up calls; with ``peaks``, each round also takes a ``sample_peak`` into it."""
    for fn in fns.values():
        fn()
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        if peaks is not None:
            sample_peak(peaks)
        for k, fn in fns.items():
            began = time.perf_counter()
            for _ in range(calls):
                fn()
            times[k].append((time.perf_counter() - began) / calls)
    return {k: statistics.median(v) for k, v in times.items()}
