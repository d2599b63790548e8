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
from client.evaluate import ModelFacts, draw_episode, run_model_episode
from compdiffuser.envs import LEGACY_ENV, env_names
from compdiffuser.episodes import episode_seed
from server.launch import ServerProcess


def drive_model(target: str, info, episodes_per_task: int, seed: int, out: Path) -> tuple:
    """One model's episodes through the server: one figure per task (its first episode), and the table row
    (name, version, episodes, success %, plan p50 and p95 as the client measured them)."""
    facts = ModelFacts.of_info(info)
    env = facts.make_env()
    successes, latencies = [], []
    tasks = range(1, facts.task_count + 1)
    try:
        with (
            PlannerClient(target, model=info.name, timeout=120) as remote,
            tqdm(total=len(tasks) * episodes_per_task, desc=info.name, unit="ep") as bar,
        ):
            for task in tasks:
                for episode in range(episodes_per_task):
                    result = run_model_episode(remote, facts, task, episode_seed(seed, task, episode), env=env)
                    successes.append(result.success)
                    latencies.extend(result.plan_seconds)
                    if episode == 0:
                        path = out / f"{info.name}-task{task}.png"
                        draw_episode(
                            facts, result, path, title(info, facts.family.run_label(result.settings), task, result)
                        )
                    bar.update(1)
    finally:
        env.close()
    p50, p95 = np.percentile(latencies, 50), np.percentile(latencies, 95)
    return info.name, info.version, len(successes), 100 * np.mean(successes), p50, p95


def title(info, how: str, task: int, result) -> str:
    outcome = "success" if result.success else "failure"
    return f"{info.name} {info.version} task {task}: {outcome} (over gRPC, seed {result.seed}, {how})"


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
            models = [info for info in client.list_models() if (info.env or LEGACY_ENV) in env_names()]
        if not models:
            raise SystemExit(
                f"the server found no models of a known env ({', '.join(env_names())}) under {args.models}/"
            )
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
