"""Datasets generated in shards of independent episodes: resumable, parallel, the same whatever the split.

A generator whose every episode is seeded on its own (from the dataset seed and the episode index) can
write its episodes in shards under ``OUT.parts/`` and keep the finished ones when it is stopped and rerun,
and can spread the shards over worker processes: the episodes do not depend on which process played them
or in what order. ``settings.json`` in the parts folder records everything that decides the episodes, so
shards of another recipe are never mixed in. The finished arrays are written in OGBench's layout
(``OUT`` for the training episodes, ``OUT-val.npz`` for the validation ones).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from compdiffuser.data import DATASET_KEYS, save

EpisodePlayer = Callable[[range], dict[str, np.ndarray]]
"""Plays the episodes with the given indices and returns their rows concatenated, OGBench's keys. Must be
picklable (a module-level function, or a ``functools.partial`` of one) for worker processes."""


@dataclass(frozen=True)
class ShardPlan:
    """How one dataset is cut: ``train`` + ``validation`` episodes of ``episode_steps`` rows, in shards
    (``validation`` None: no validation split at all, not even an empty one)."""

    name: str  # for the progress lines, e.g. "antmaze-giant-stitch"
    settings: dict  # everything that decides the episodes (JSON-serialisable)
    train: int
    validation: int | None
    episode_steps: int
    shard_episodes: int = 50

    @property
    def total(self) -> int:
        return self.train + (self.validation or 0)

    def bounds(self) -> list[tuple[int, int]]:
        step = self.shard_episodes
        return [(first, min(first + step, self.total)) for first in range(0, self.total, step)]


def shard_path(parts: Path, first: int, last: int) -> Path:
    return parts / f"episodes-{first:05d}-{last:05d}.npz"


def _write_shard(job: tuple[EpisodePlayer, int, int, str]) -> tuple[int, float]:
    play, first, last, parts = job
    start = time.perf_counter()
    arrays = play(range(first, last))
    path = shard_path(Path(parts), first, last)
    scratch = path.with_name(f".{os.getpid()}-{path.name}")  # one writer per scratch file
    np.savez(scratch, **arrays)
    os.replace(scratch, path)  # a shard exists only once it is complete
    return last - first, time.perf_counter() - start


def _stamp(parts: Path, settings: dict) -> None:
    text = json.dumps(settings, sort_keys=True)
    stamp = parts / "settings.json"
    if stamp.exists() and stamp.read_text() != text:
        raise ValueError(f"{parts}: written with other settings ({stamp.read_text()}, now {text}); remove it")
    stamp.write_text(text)


def generate(plan: ShardPlan, play: EpisodePlayer, out: Path, workers: int = 1, log=sys.stderr) -> dict:
    """Generate (or finish generating) ``plan``'s episodes into ``out`` and return the arrays (``val_*`` keys
    for the validation episodes). Prints the episodes done and the env steps per second as shards finish."""
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    _stamp(parts, plan.settings)
    bounds = plan.bounds()
    todo = [(play, a, b, str(parts)) for a, b in bounds if not shard_path(parts, a, b).exists()]
    already = done = plan.total - sum(b - a for _, a, b, _ in todo)
    print(f"{plan.name}: {plan.total} episodes, {already} already in {parts}", file=log, flush=True)
    start = time.perf_counter()
    if todo:
        context = multiprocessing.get_context("spawn")
        with context.Pool(max(1, min(workers, len(todo)))) as pool:
            for count, _ in pool.imap_unordered(_write_shard, todo):
                done += count
                rate = (done - already) * plan.episode_steps / (time.perf_counter() - start)
                print(f"  {done}/{plan.total} episodes, {rate:.0f} steps/s", file=log, flush=True)
    shards = [np.load(shard_path(parts, a, b)) for a, b in bounds]
    arrays = {k: np.concatenate([s[k] for s in shards]) for k in DATASET_KEYS}
    train_rows = plan.train * plan.episode_steps
    result = {k: v[:train_rows] for k, v in arrays.items()}
    if plan.validation is not None:
        result.update({f"val_{k}": v[train_rows:] for k, v in arrays.items()})
    save(out, result)
    return result
