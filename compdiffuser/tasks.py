"""OGBench's evaluation tasks as planner problems: a start and a goal in a model's planned state.

Benchmarks, warm-ups and tests plan "task 1" of whatever model they are given; this is the one place that
knows how to get it for each env: a point maze's task cells, or cube-single's task reset (with reset seed
0, so the same problem every time) read through the model's state indices.
"""

from __future__ import annotations

import functools

import numpy as np

from compdiffuser.checkpoint import DataInfo


def task_count(data: DataInfo) -> int:
    if data.env == "cube-single":
        from compdiffuser.cube import TASK_NAMES

        return len(TASK_NAMES)
    from compdiffuser.mazes import get_maze

    return len(get_maze(data.maze).tasks)


def task_problem(data: DataInfo, task_id: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) of OGBench task ``task_id`` in the planned state of a model trained on ``data``."""
    if not 1 <= task_id <= task_count(data):
        raise ValueError(f"task_id: expected 1..{task_count(data)}, got {task_id}")
    if data.env == "cube-single":
        start, goal = _cube_task_observations(task_id)
        return data.state_of(start), data.state_of(goal)
    from compdiffuser.mazes import get_maze

    start, goal = get_maze(data.maze).task_xy(task_id)
    return np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)


@functools.lru_cache(maxsize=8)
def _cube_task_observations(task_id: int) -> tuple[np.ndarray, np.ndarray]:
    from compdiffuser.cube import make_env

    env = make_env(mode="task")
    try:
        env.action_space.seed(0)
        observation, info = env.reset(seed=0, options={"task_id": task_id})
        return np.asarray(observation, dtype=np.float64), np.asarray(info["goal"], dtype=np.float64)
    finally:
        env.close()
