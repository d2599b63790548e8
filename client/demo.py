"""The main job: start the planning server on the shipped models, drive MuJoCo episodes through it, stop it.

    python -m client.demo [--models models] [--episodes-per-task 1] [--out out/demo]

The server runs as its own process (``python -m server``) on a free loopback port; the episode runner
talks to it only through ``PlannerClient`` over gRPC, exactly as a robot controller would. For every
served model it runs OGBench's five tasks of that model's maze, prints success and plan latency, writes
one PNG per task (plan and executed path), then stops the server with SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.client import PlannerClient
from client.episodes import episode_seed, run_episode
from client.plots import plot_plan
from compdiffuser.mazes import get_maze, make_env
from server.launch import ServerProcess


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"), help="model repository")
    parser.add_argument("--episodes-per-task", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="where the figures go")
    args = parser.parse_args(argv)

    began = time.monotonic()
    server = ServerProcess(args.models, log_level="WARNING").start()
    port = server.port
    print(f"server up on {server.target} after {time.monotonic() - began:.1f} s", file=sys.stderr)
    rows = []
    try:
        with PlannerClient(f"127.0.0.1:{port}", timeout=120) as client:
            models = client.list_models()
            if not models:
                raise SystemExit(f"the server found no models under {args.models}/")
            for info in models:
                if info.maze not in ("medium", "large", "giant"):
                    continue
                maze = get_maze(info.maze)
                env = make_env(info.maze)
                remote = PlannerClient(f"127.0.0.1:{port}", model=info.name, timeout=120)
                successes, latencies = [], []
                tasks = range(1, len(maze.tasks) + 1)
                with tqdm(total=len(tasks) * args.episodes_per_task, desc=info.name, unit="ep") as bar:
                    for task in tasks:
                        for episode in range(args.episodes_per_task):
                            result = run_episode(
                                remote, info.maze, task, episode_seed(args.seed, task, episode), env=env
                            )
                            successes.append(result.success)
                            latencies.extend(result.plan_seconds)
                            if episode == 0:
                                plot_plan(
                                    maze,
                                    result.plans[0][1],
                                    result.start,
                                    result.goal,
                                    args.out / f"{info.name}-task{task}.png",
                                    executed=result.path,
                                    waypoints=result.plan_waypoints[0],
                                    title=f"{info.name} {info.version} task {task}: "
                                    f"{'success' if result.success else 'failure'} (over gRPC, seed {result.seed}, "
                                    f"route {result.settings.get('route', 'off')})",
                                )
                            bar.update(1)
                remote.close()
                env.close()
                rows.append(
                    (
                        info.name,
                        info.version,
                        len(successes),
                        100 * np.mean(successes),
                        np.percentile(latencies, 50),
                        np.percentile(latencies, 95),
                    )
                )
    finally:
        server.stop()  # SIGTERM: the server finishes what is in flight and exits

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
