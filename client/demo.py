"""The main job: start the planning server on the shipped models, drive MuJoCo episodes through it, stop it.

    python -m client.demo [--models models] [--episodes-per-task 1] [--out out/demo]

The server runs as its own process (``python -m server``) on a free loopback port; the episode runner
talks to it only through ``PlannerClient`` over gRPC, exactly as a robot controller would. For every
served model it runs OGBench's five tasks of that model's env (its maze, or cube-single), prints success
and plan latency, writes one PNG per task (plan and executed path), then stops the server with SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.client import PlannerClient
from client.cube_episodes import run_cube_episode
from client.episodes import episode_seed, run_episode
from client.plots import plot_cube_episode, plot_plan
from compdiffuser import cube
from compdiffuser.mazes import get_maze, make_env
from server.launch import ServerProcess

MAZES = ("medium", "large", "giant")


def drive_model(target: str, info, episodes_per_task: int, seed: int, out: Path) -> tuple:
    """One model's episodes through the server: one figure per task (its first episode), and the table row
    (name, version, episodes, success %, plan p50 and p95 as the client measured them)."""
    cube_model = info.env == "cube-single"
    maze = None if cube_model else get_maze(info.maze)
    env = cube.make_env(mode="task") if cube_model else make_env(info.maze)
    successes, latencies = [], []
    tasks = range(1, (len(cube.TASK_NAMES) if cube_model else len(maze.tasks)) + 1)
    try:
        with (
            PlannerClient(target, model=info.name, timeout=120) as remote,
            tqdm(total=len(tasks) * episodes_per_task, desc=info.name, unit="ep") as bar,
        ):
            for task in tasks:
                for episode in range(episodes_per_task):
                    reset_seed = episode_seed(seed, task, episode)
                    if cube_model:
                        result = run_cube_episode(
                            remote, info.state_indices, task, reset_seed, env=env, fields=info.state_fields
                        )
                    else:
                        result = run_episode(remote, info.maze, task, reset_seed, env=env)
                    successes.append(result.success)
                    latencies.extend(result.plan_seconds)
                    if episode == 0:
                        draw(maze, info, task, result, out / f"{info.name}-task{task}.png")
                    bar.update(1)
    finally:
        env.close()
    p50, p95 = np.percentile(latencies, 50), np.percentile(latencies, 95)
    return info.name, info.version, len(successes), 100 * np.mean(successes), p50, p95


def draw(maze, info, task: int, result, path: Path) -> None:
    outcome = "success" if result.success else "failure"
    if maze is None:  # cube-single: the gripper's and the cube's paths
        title = f"{info.name} {info.version} task {task}: {outcome} (over gRPC, seed {result.seed}, actions)"
        plot_cube_episode(info.state_fields, result.plans[0][1], result.path, result.goal, path, title)
        return
    plot_plan(
        maze,
        result.plans[0][1],
        result.start,
        result.goal,
        path,
        executed=result.path,
        waypoints=result.plan_waypoints[0],
        title=f"{info.name} {info.version} task {task}: {outcome} (over gRPC, seed {result.seed}, "
        f"route {result.settings.get('route', 'off')})",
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
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="where the figures go")
    args = parser.parse_args(argv)

    began = time.monotonic()
    server = ServerProcess(args.models, log_level="WARNING").start()
    print(f"server up on {server.target} after {time.monotonic() - began:.1f} s", file=sys.stderr)
    try:
        with PlannerClient(server.target, timeout=120) as client:
            models = [info for info in client.list_models() if info.maze in MAZES or info.env == "cube-single"]
        if not models:
            raise SystemExit(f"the server found no maze or cube models under {args.models}/")
        rows = [drive_model(server.target, info, args.episodes_per_task, args.seed, args.out) for info in models]
    finally:
        server.stop()  # SIGTERM: the server finishes what is in flight and exits

    print(_machine())
    header = f"{'model':<26} {'version':>7} {'episodes':>8} {'success %':>9} {'plan p50 s':>10} {'plan p95 s':>10}"
    print(header)
    print("-" * len(header))
    for name, version, episodes, success, p50, p95 in rows:
        print(f"{name:<26} {version:>7} {episodes:>8} {success:>9.0f} {p50:>10.3f} {p95:>10.3f}")
    print(
        f"figures in {args.out}/; {time.monotonic() - began:.0f} s in all (plan latency measured by the client, "
        "including gRPC)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
