"""The main job, library stage: plan OGBench's five evaluation tasks with every shipped model, in process.

    python -m client.demo [--models models] [--out out/demo] [--seed 0]

For each model in the repository (latest version) and each task of its maze, plan from the task's start
to its goal with the model's default settings, then print plan length, latency and the share of plan
frames that fall inside a wall, and write one PNG per task. The service issues replace the in-process
planner with the gRPC client and add MuJoCo episodes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from client.plots import plot_plan
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.mazes import get_maze
from compdiffuser.planner import Planner
from compdiffuser.train import available_cpus


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"), help="model repository")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="where the figures go")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())

    repository = find_model_dirs(args.models)
    if not repository:
        print(
            f"no models under {args.models}/; train one with "
            "`python -m compdiffuser.train --config configs/pointmaze-medium-stitch.toml`",
            file=sys.stderr,
        )
        return 1
    header = f"{'model':<28} {'task':>4} {'chunks':>6} {'frames':>6} {'in wall':>8} {'score':>8} {'seconds':>8}"
    print(header)
    print("-" * len(header))
    for name, versions in repository.items():
        planner = Planner.load(versions[-1])
        maze = get_maze(planner.manifest.data.maze)
        for task in range(1, len(maze.tasks) + 1):
            start, goal = maze.task_xy(task)
            result = planner.plan(start, goal, seed=args.seed)
            in_wall = float(np.mean(maze.xy_in_wall(result.trajectory)))
            figure = args.out / f"{name}-task{task}.png"
            plot_plan(
                maze,
                result.trajectory,
                start,
                goal,
                figure,
                chunks=result.chunks,
                title=f"{name} {planner.version}, task {task}, {result.mode}, seed {result.seed}",
            )
            print(
                f"{name:<28} {task:>4} {result.num_chunks:>6} {len(result.trajectory):>6} {in_wall:>8.1%} "
                f"{result.score:>8.3f} {result.timings['total_s']:>8.3f}"
            )
    print(f"figures in {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
