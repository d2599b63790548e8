"""OGBench's evaluation tasks as planner problems: a start and a goal in a model's planned state.

Benchmarks, warm-ups and tests plan "task 1" of whatever model they are given; the model's env family
(``compdiffuser.envs``) knows how to get it: a maze's task cells, or cube-single's task reset (with reset seed
0, so the same problem every time) read through the model's state indices.
"""

from __future__ import annotations

import numpy as np

from compdiffuser.checkpoint import DataInfo
from compdiffuser.envs import get_env


def task_count(data: DataInfo) -> int:
    return get_env(data.env).task_count(data)


def task_problem(data: DataInfo, task_id: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) of OGBench task ``task_id`` in the planned state of a model trained on ``data``."""
    if not 1 <= task_id <= task_count(data):
        raise ValueError(f"task_id: expected 1..{task_count(data)}, got {task_id}")
    return get_env(data.env).task_problem(data, task_id)
