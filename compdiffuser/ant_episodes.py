"""MuJoCo episodes of OGBench's ant mazes (``antmaze-{medium,large,giant}-v0``), planning xy and acting through
the inverse dynamics closed loop.

The plan is over the ant's xy; its legs are the inverse dynamics' job. Every env step the runner finds how far
along the plan the ant has come (the plan frame nearest to its xy, searched forward from the last one, so a plan
that passes the same place twice is followed in order), aims a fixed path length further along the plan
(``Tracking``), and asks the planner for the action from the ant's whole 29-d observation toward that xy (``act``:
the service's ``Act``, or ``Planner.act`` in process). Tracking progress rather than the clock keeps the target
within the ``max_ahead`` env steps the inverse dynamics was trained for when the ant runs behind its plan, which
the noisy expert's data makes likely.

Episodes follow OGBench's evaluation: the env's own task reset (start and goal with its noise) under an
explicit seed, its success test (within 0.5 of the goal), 1,000 steps, and 30 more steps after the first
success as the reference's runner does. Replanning is the reference's ``ada_dist`` rule with its ant settings
(a drift of 4 units from the previous target, 50 steps of discount; ``ANT_REPLAN``) on every maze. The ant can
fall over or get stuck against a wall: the result keeps the torso's height at every step, whether it fell (the
height below ``FALLEN_HEIGHT``) and whether it ended stuck (it moved less than ``STUCK_DISTANCE`` over the last
``STUCK_STEPS`` steps without success).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from compdiffuser import antmaze
from compdiffuser.episodes import STEPS_AFTER_SUCCESS, EpisodeResult, PlanRecord, ReplanPolicy, reset_task
from compdiffuser.types import PlanOptions

CONTROLS = ("track",)
ANT_REPLAN = ReplanPolicy(max_replans=10, distance_threshold=4.0, waypoint_discount=50, overtime=150)
FALLEN_HEIGHT = 0.3  # torso z; the ant stands at about 0.55-0.75 and lies at about 0.2-0.3 on its back
STUCK_STEPS = 100
STUCK_DISTANCE = 0.5


@dataclass(frozen=True)
class Tracking:
    """How the closed loop aims the inverse dynamics along a plan: ``distance`` (units of path length) past the
    ant's progress, which is searched at most ``search`` plan frames (env steps) ahead each step. A distance, not
    a frame count, so that a plan's pace does not matter: a route's (planned at the point's 0.2 units a step)
    and a model's (the noisy expert's pace) aim the same way. It should stay within what ``max_ahead`` env steps
    of the dataset's ant cover (about 1.5 units at 11 steps)."""

    distance: float = 1.0
    search: int = 40

    def __post_init__(self):
        if not self.distance > 0 or self.search < 1:
            raise ValueError(f"tracking: expected distance > 0 and search >= 1, got {self.distance}, {self.search}")

    def target(self, plan: np.ndarray, arc: np.ndarray, progress: int) -> np.ndarray:
        """The plan's point ``distance`` along it past frame ``progress`` (``arc``: its cumulative path length)."""
        index = int(np.searchsorted(arc, arc[progress] + self.distance))
        return plan[min(index, len(plan) - 1)]


def arc_length(plan: np.ndarray) -> np.ndarray:
    """Cumulative xy path length of a plan (frames, D), 0 at its first frame."""
    steps = np.linalg.norm(np.diff(plan[:, :2], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass
class AntEpisodeResult(EpisodeResult):
    """An ``EpisodeResult`` (``path``: the ant's xy) with the torso's height at every state and what went wrong."""

    heights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fell: bool = False
    stuck: bool = False

    def outcome(self) -> dict:
        return {"fell": self.fell, "stuck": self.stuck, "min_height": float(self.heights.min(initial=np.inf))}


def progress_along(plan: np.ndarray, xy: np.ndarray, index: int, search: int) -> int:
    """The frame of ``plan`` (frames, 2) nearest to ``xy`` among ``index .. index + search`` (never backwards)."""
    window = plan[index : index + search + 1]
    return index + int(np.argmin(np.linalg.norm(window - xy, axis=1)))


def run_episode(
    planner,
    maze: str,
    state_of: Callable[[np.ndarray], np.ndarray],
    task_id: int,
    seed: int,
    options: PlanOptions | None = None,
    *,
    replan: ReplanPolicy | None = None,
    tracking: Tracking | None = None,
    max_steps: int = 1000,
    env=None,
) -> AntEpisodeResult:
    """Reset OGBench task ``task_id`` of ``antmaze-<maze>-v0`` under ``seed``, plan from the ant's xy to the goal's
    with ``options`` (unset options take the planner's defaults), and drive the ant for up to ``max_steps`` steps
    (module docstring). ``state_of``: the model's planned state (xy first) of an observation."""
    replan = ANT_REPLAN if replan is None else replan
    tracking = tracking or Tracking()
    options = PlanOptions.of(options)
    own_env = env is None
    env = antmaze.make_env(maze) if own_env else env
    try:
        observation, goal_observation = reset_task(env, maze, task_id, seed)
        start, goal = state_of(observation), state_of(goal_observation)
        record = PlanRecord(planner, goal, options, seed, replan)
        return _drive(
            env.unwrapped,
            planner,
            maze,
            task_id,
            seed,
            observation,
            start,
            goal,
            record,
            replan,
            tracking,
            max_steps,
            options,
            state_of,
        )
    finally:
        if own_env:
            env.close()


def _drive(
    unwrapped,
    planner,
    maze,
    task_id,
    seed,
    observation,
    start,
    goal,
    record,
    replan,
    tracking,
    max_steps,
    options,
    state_of,
) -> AntEpisodeResult:
    """The closed loop: track the plan with the inverse dynamics, replan on drift or overtime."""
    fused, _, _, chunks_used = record.make(0, start, options.num_chunks)  # one xy per env step
    plan_step, plan_length, progress, arc = 0, len(fused), 0, arc_length(fused)
    xy, path, heights = start, [start], [float(observation[2])]
    previous_target = fused[0]
    success_step: int | None = None
    steps = 0
    for step in range(max_steps):
        if step > 0 and len(record.plans) - 1 < replan.max_replans:
            drifted = np.linalg.norm(xy - previous_target) > replan.distance_threshold
            overdue = (step - plan_step - replan.overtime) > plan_length
            if drifted or overdue:
                done = max(0, step - plan_step - replan.waypoint_discount) / plan_length
                chunks = options.num_chunks if record.routed else max(1, math.ceil((1 - done) * chunks_used))
                fused, _, _, chunks_used = record.make(step, xy, chunks)
                plan_step, plan_length, progress, arc = step, len(fused), 0, arc_length(fused)
        progress = progress_along(fused, xy, progress, tracking.search)
        target = tracking.target(fused, arc, progress)
        action = np.asarray(planner.act(observation, target), dtype=np.float64).reshape(-1)
        observation, _, _, _, info = unwrapped.step(np.clip(action, -1.0, 1.0))
        observation = np.asarray(observation, dtype=np.float64)
        xy = state_of(observation)
        path.append(xy)
        heights.append(float(observation[2]))
        previous_target = target
        steps = step + 1
        if success_step is None and info["success"]:
            success_step = steps
        if success_step is not None and steps >= success_step + STEPS_AFTER_SUCCESS:
            break
    path_array, height_array = np.stack(path), np.asarray(heights)
    recent = path_array[-STUCK_STEPS:]
    moved = float(np.linalg.norm(recent[-1] - recent[0])) if len(recent) > 1 else 0.0
    return AntEpisodeResult(
        maze=maze,
        task_id=task_id,
        seed=seed,
        success=success_step is not None,
        success_step=success_step,
        steps=steps,
        start=start,
        goal=goal,
        path=path_array,
        plans=record.plans,
        plan_seconds=record.seconds,
        plan_waypoints=record.waypoints,
        settings={**record.settings, "aim": tracking.distance},
        heights=height_array,
        fell=bool(np.any(height_array < FALLEN_HEIGHT)),
        stuck=success_step is None and len(recent) >= STUCK_STEPS and moved < STUCK_DISTANCE,
    )
