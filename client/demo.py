"""The main job: start the planning server on the shipped models, drive MuJoCo episodes through it, stop it.

    python -m client.demo [--models models] [--episodes-per-task 1] [--tasks 1 2 ...] [--out out/demo]

The server runs as its own process (``python -m server``) on a free loopback port; the episode runner
talks to it only through ``PlannerClient`` over gRPC, exactly as a robot controller would. For every
served model it runs OGBench's five tasks of that model's env (its maze, or cube-single; ``--tasks``: the
ones named) twice on the same seeds: with the model's default (every shipped model's is the ``direct`` route
over its dataset's states, no diffusion) and with plain composition (``route off``: the method as
published, in the model's default mode), so that the first thing a newcomer runs shows what the route and
what the composition each do. It prints both rows per model (success and plan latency), writes one PNG per
task with the two episodes side by side (plan and executed path), then stops the server with SIGTERM. A
model whose default already is plain composition runs once.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.image
import numpy as np
from tqdm import tqdm

from client.client import PlannerClient
from client.evaluate import ModelFacts, draw_episode, run_model_episode
from compdiffuser.envs import LEGACY_ENV, env_names
from compdiffuser.episodes import episode_seed
from compdiffuser.types import PlanOptions, Route
from server.launch import ServerProcess

COMPOSITION = PlanOptions(route=Route.OFF)  # plain composition in the model's default mode and chunk count


@dataclass
class Run:
    """One way of planning a model's episodes (``options``: ``None`` for the model's defaults) and what its
    episodes gave: their outcomes and plan latencies, and each task's first episode (for its figure)."""

    label: str
    options: PlanOptions | None
    successes: list[bool] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    first_episodes: dict[int, object] = field(default_factory=dict)

    @property
    def settings(self) -> dict:
        """What the server planned the first episode's first plan with (route, mode, chunks, ...)."""
        return next(iter(self.first_episodes.values())).settings

    def row(self, info) -> tuple:
        """The table row: name, version, label, route, mode, episodes, success %, plan p50 and p95 (seconds,
        as the client measured them, gRPC included)."""
        route, mode = _value(self.settings.get("route")), _value(self.settings.get("mode")) or "-"
        p50, p95 = np.percentile(self.latencies, 50), np.percentile(self.latencies, 95)
        success = 100 * np.mean(self.successes)
        return info.name, info.version, self.label, route, mode, len(self.successes), success, p50, p95


def _value(option) -> str | None:
    """An option as the table and the titles print it: an enum member's value, ``None`` for nothing sampled."""
    return getattr(option, "value", option)


def runs_of(facts: ModelFacts) -> list[Run]:
    """The model's default and, unless that already is plain composition, plain composition beside it."""
    runs = [Run("default", None)]
    if Route(facts.default_route) != Route.OFF:
        runs.append(Run("composition", COMPOSITION))
    return runs


def drive_model(
    target: str, info, episodes_per_task: int, seed: int, out: Path, tasks: list[int] | None = None
) -> list[tuple]:
    """One model's episodes through the server, each run (``runs_of``) on the same tasks (``None``: all of its
    env's) and seeds: one figure per task (its first episode, the runs side by side) and one table row per run
    (``Run.row``)."""
    facts = ModelFacts.of_info(info)
    runs = runs_of(facts)
    env = facts.make_env()
    tasks = tasks or range(1, facts.task_count + 1)
    try:
        with PlannerClient(target, model=info.name, timeout=120) as remote:
            for run in runs:
                drive_run(remote, facts, run, tasks, episodes_per_task, seed, env)
    finally:
        env.close()
    for task in tasks:
        draw_task(facts, runs, task, out / f"{info.name}-task{task}.png")
    return [run.row(info) for run in runs]


def drive_run(remote: PlannerClient, facts: ModelFacts, run: Run, tasks, episodes_per_task: int, seed: int, env):
    """``run``'s episodes, every task's from the same seeds whichever the run, so its rows and panels compare
    with the other run's on the same problems and resets."""
    with tqdm(total=len(tasks) * episodes_per_task, desc=f"{facts.name} {run.label}", unit="ep") as bar:
        for task in tasks:
            for episode in range(episodes_per_task):
                result = run_model_episode(remote, facts, task, episode_seed(seed, task, episode), run.options, env=env)
                run.successes.append(result.success)
                run.latencies.extend(result.plan_seconds)
                run.first_episodes.setdefault(task, result)
                bar.update(1)


def draw_task(facts: ModelFacts, runs: list[Run], task: int, path: Path) -> Path:
    """One PNG of ``task``'s first episode under every run, side by side (left: the default), each panel as
    the model's env family draws an episode."""
    if len(runs) == 1:
        return draw_episode(facts, runs[0].first_episodes[task], path, title(facts, runs[0], task))
    with tempfile.TemporaryDirectory() as scratch:
        panels = [
            draw_episode(facts, run.first_episodes[task], Path(scratch) / f"{i}.png", title(facts, run, task))
            for i, run in enumerate(runs)
        ]
        return side_by_side(panels, path)


def title(facts: ModelFacts, run: Run, task: int) -> str:
    """A panel's title: model, task, which run and what it planned with, outcome and seed."""
    result = run.first_episodes[task]
    route, mode = _value(result.settings.get("route")), _value(result.settings.get("mode"))
    how = f"route {route}, mode {mode}, {result.settings.get('num_chunks')} chunks" if mode else f"route {route}"
    outcome = "success" if result.success else "failure"
    return f"{facts.name} {facts.version} task {task}, {run.label} ({how}): {outcome} (over gRPC, seed {result.seed})"


def side_by_side(panels: list[Path], path: Path) -> Path:
    """The PNGs ``panels`` joined left to right into ``path``, pixel for pixel (no resampling); a shorter
    panel is padded with white below."""
    images = [matplotlib.image.imread(panel) for panel in panels]
    height = max(image.shape[0] for image in images)
    padded = [np.pad(image, ((0, height - image.shape[0]), (0, 0), (0, 0)), constant_values=1.0) for image in images]
    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, np.concatenate(padded, axis=1))
    return path


def print_table(rows: list[tuple]) -> None:
    """Both rows of every model (its default, then plain composition) under one header."""
    header = (
        f"{'model':<26} {'version':>7} {'plan':<12} {'route':<8} {'mode':<24} {'episodes':>8} {'success %':>9} "
        f"{'plan p50 s':>10} {'plan p95 s':>10}"
    )
    print(header)
    print("-" * len(header))
    for name, version, label, route, mode, episodes, success, p50, p95 in rows:
        print(
            f"{name:<26} {version:>7} {label:<12} {route:<8} {mode:<24} {episodes:>8} {success:>9.0f} "
            f"{p50:>10.3f} {p95:>10.3f}"
        )


def _machine() -> str:
    """The machine's measured fp32 matmul peak, so that the latencies below compare with other machines'
    (the server ran here, on the same CPUs). Measured after the server stopped, with as many threads."""
    try:
        import torch

        from compdiffuser.runtime import available_cpus, machine_line, matmul_peak
    except ImportError:
        return "machine: matmul peak not measured (PyTorch is not installed beside the client)"
    torch.set_num_threads(available_cpus())
    return machine_line(matmul_peak())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"), help="model repository")
    parser.add_argument("--episodes-per-task", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", type=int, nargs="+", help="OGBench task ids to run (default: all of each env's)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="where the figures go")
    args = parser.parse_args(argv)

    began = time.monotonic()
    server = ServerProcess(args.models, log_level="WARNING").start()
    print(f"server up on {server.target} after {time.monotonic() - began:.1f} s", file=sys.stderr)
    try:
        with PlannerClient(server.target, timeout=120) as client:
            models = [info for info in client.list_models() if (info.env or LEGACY_ENV) in env_names()]
        if not models:
            raise SystemExit(
                f"the server found no models of a known env ({', '.join(env_names())}) under {args.models}/"
            )
        rows = [
            row
            for info in models
            for row in drive_model(server.target, info, args.episodes_per_task, args.seed, args.out, args.tasks)
        ]
    finally:
        server.stop()  # SIGTERM: the server finishes what is in flight and exits

    print(_machine())
    print_table(rows)
    print(
        f"figures in {args.out}/ (per task: the default left, plain composition right); "
        f"{time.monotonic() - began:.0f} s in all (plan latency measured by the client, including gRPC)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
