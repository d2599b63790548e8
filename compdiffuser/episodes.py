"""MuJoCo episodes on OGBench point mazes, driven by any planner with ``Planner.plan``'s signature.

The same runner evaluates an in-process ``compdiffuser.Planner`` and (later) the gRPC client. It follows
the reference's evaluation (method.md §5): 1000 steps on the unwrapped env, success once the point is
within 1.0 of the goal, 30 more steps after the first success, a plan at step 0 and the distance-based
replanning rule on the giant maze. Two ways to act:

- ``waypoints``: the P controller ``clip(5 (wp_i - xy), -1, 1)`` toward the plan's i-th waypoint, the plan
  linearly interpolated to one waypoint per env step (a strided model plans every k-th state);
- ``actions``: the plan's inverse-dynamics actions, each held for the k env steps between two frames. They
  are open loop between plans, so this control replans on drift on every maze (``ACTIONS_REPLAN``, the
  giant rule): open loop, with the medium and large mazes' rule of one plan, the point drifts off the plan
  (README, "Actions"). Pass ``replan=ReplanPolicy(max_replans=0)`` for one open-loop plan.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from compdiffuser.mazes import get_maze, make_env, seeded_global_numpy
from compdiffuser.types import PlanOptions, Route, result_options

CONTROLS = ("waypoints", "actions")
P_GAIN = 5.0
STEPS_AFTER_SUCCESS = 30


class PlanLike(Protocol):
    trajectory: np.ndarray
    actions: np.ndarray
    num_chunks: int
    stride: int
    mode: str
    num_candidates: int
    denoise_steps: int


class PlannerLike(Protocol):
    """``Planner`` in process or ``PlannerClient`` over gRPC: the same ``plan`` signature."""

    def plan(self, start, goal, options: PlanOptions | None = None, *, seed: int | None = None) -> PlanLike: ...


@dataclass(frozen=True)
class ReplanPolicy:
    """The reference's ``ada_dist`` replanning (method.md §5.2); ``max_replans = 0`` disables it."""

    max_replans: int = 0
    distance_threshold: float = 1.0
    waypoint_discount: int = 10
    overtime: int = 150


REPLAN_POLICIES = {
    "medium": ReplanPolicy(max_replans=0),
    "large": ReplanPolicy(max_replans=0),
    "giant": ReplanPolicy(max_replans=10),
}
ACTIONS_REPLAN = ReplanPolicy(max_replans=10)  # the actions control's default on every maze


@dataclass
class EpisodeResult:
    maze: str
    task_id: int
    seed: int
    success: bool
    success_step: int | None
    steps: int
    start: np.ndarray
    goal: np.ndarray
    path: np.ndarray
    plans: list[tuple[int, np.ndarray]] = field(default_factory=list)
    plan_seconds: list[float] = field(default_factory=list)
    plan_waypoints: list[np.ndarray | None] = field(default_factory=list)  # each plan's route waypoints, if any
    settings: dict = field(default_factory=dict)  # mode, num_chunks, ..., of plan 0, and the replan policy

    @property
    def replans(self) -> int:
        return max(len(self.plans) - 1, 0)

    def outcome(self) -> dict:
        """What an evaluation's record keeps of this episode beyond success, steps and replans (none here)."""
        return {}


def densify(trajectory: np.ndarray, stride: int) -> np.ndarray:
    """Linear interpolation of a plan whose frames are ``stride`` env steps apart to one frame per step."""
    if stride == 1:
        return trajectory
    frames = np.arange(len(trajectory)) * stride
    dense_t = np.arange(frames[-1] + 1)
    return np.stack([np.interp(dense_t, frames, trajectory[:, d]) for d in range(trajectory.shape[1])], axis=1)


def episode_seed(seed: int, task_id: int, episode: int) -> int:
    """A distinct, reproducible seed per (evaluation seed, task, episode)."""
    return seed * 1_000_003 + task_id * 10_007 + episode


def run_episode(
    planner: PlannerLike,
    maze: str,
    task_id: int,
    seed: int,
    options: PlanOptions | None = None,
    *,
    control: str = "waypoints",
    replan: ReplanPolicy | None = None,
    max_steps: int = 1000,
    env=None,
    **overrides,
) -> EpisodeResult:
    """Reset OGBench task ``task_id`` under ``seed`` (start and goal get OGBench's reset noise), plan with
    ``options`` (``PlanOptions``; keyword arguments override its fields), and drive the point for up to
    ``max_steps`` steps. Unset options take the planner's defaults. A replan of a route plan (``route``,
    or the model's default route) recomputes the route from where the agent is, with the first plan's
    chunks per segment; a plain plan replans with fewer chunks as it progresses (the reference's rule)."""
    if control not in CONTROLS:
        raise ValueError(f"control: expected one of {list(CONTROLS)}, got {control!r}")
    options = PlanOptions.of(options, **overrides)
    if replan is None:
        replan = ACTIONS_REPLAN if control == "actions" else REPLAN_POLICIES[maze]
    own_env = env is None
    env = make_env(maze) if own_env else env
    try:
        start, goal = reset_task(env, maze, task_id, seed)
        record = PlanRecord(planner, goal, options, seed, replan)
        return _drive(env.unwrapped, maze, task_id, seed, start, goal, record, control, replan, max_steps, options)
    finally:
        if own_env:
            env.close()


def reset_task(env, maze: str, task_id: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Reset ``env`` to OGBench task ``task_id`` under ``seed``, everything the reset draws seeded (the
    action space, and NumPy's global RNG that the maze's reset noise comes from); (start, goal)."""
    spec = get_maze(maze)
    if not 1 <= task_id <= len(spec.tasks):
        raise ValueError(f"task_id: expected 1..{len(spec.tasks)}, got {task_id}")
    env.action_space.seed(seed)
    with seeded_global_numpy(seed):
        observation, info = env.reset(seed=seed, options={"task_id": task_id})
    return np.asarray(observation, dtype=np.float64).copy(), np.asarray(info["goal"], dtype=np.float64).copy()


class PlanRecord:
    """Makes an episode's plans (each seeded from the episode's seed) and keeps what the result reports."""

    def __init__(self, planner: PlannerLike, goal: np.ndarray, options: PlanOptions, seed: int, replan):
        self.planner, self.goal, self.options, self.seed, self.replan = planner, goal, options, seed, replan
        self.plans: list[tuple[int, np.ndarray]] = []
        self.seconds: list[float] = []
        self.waypoints: list[np.ndarray | None] = []
        self.settings: dict = {}

    @property
    def routed(self) -> bool:
        return self.settings.get("route", Route.OFF) != Route.OFF

    def make(self, step: int, position: np.ndarray, chunks: int | None) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Plan from ``position``; returns the plan densified to one target per env step, its actions, its
        stride and the chunks it used."""
        began = time.perf_counter()
        options = dataclasses.replace(self.options, num_chunks=chunks)
        result = self.planner.plan(position, self.goal, options, seed=self.seed + len(self.plans))
        # A planner that computes several episodes' plans together (client.lockstep) says so: the wall time
        # here would include its batch mates' simulation, so its pass's compute time is the plan's latency.
        timed_by_planner = getattr(self.planner, "reports_compute_time", False)
        self.seconds.append(result.timings["compute_s"] if timed_by_planner else time.perf_counter() - began)
        if not self.plans:
            self.settings.update(result_options(result), max_replans=self.replan.max_replans)
        self.plans.append((step, result.trajectory))
        self.waypoints.append(getattr(result, "waypoints", None))
        return densify(result.trajectory, result.stride), result.actions, result.stride, result.num_chunks


def _drive(
    unwrapped, maze, task_id, seed, start, goal, record: PlanRecord, control, replan, max_steps, options
) -> EpisodeResult:
    """The control loop: follow the plan (waypoints or actions), replan on drift or overtime."""
    waypoints, actions, stride, chunks_used = record.make(0, start, options.num_chunks)
    plan_step, plan_length = 0, len(waypoints)
    fused = waypoints
    path = [start]
    xy = start
    success_step: int | None = None
    previous_target = fused[0]
    steps = 0
    for step in range(max_steps):
        if step > 0 and len(record.plans) - 1 < replan.max_replans:
            drifted = np.linalg.norm(xy - previous_target) > replan.distance_threshold
            overdue = (step - plan_step - replan.overtime) > plan_length
            if drifted or overdue:
                progress = max(0, step - plan_step - replan.waypoint_discount) / plan_length
                chunks = max(1, math.ceil((1 - progress) * chunks_used))
                if record.routed:
                    chunks = options.num_chunks  # the route is recomputed from here; segments keep their count
                new_waypoints, actions, stride, chunks_used = record.make(step, xy, chunks)
                fused = np.concatenate([fused[:step], new_waypoints])
                plan_step, plan_length = step, len(new_waypoints)
        target = fused[min(step, len(fused) - 1)]
        if control == "waypoints":
            action = np.clip(P_GAIN * (target - xy), -1.0, 1.0)
        else:
            index = min((step - plan_step) // stride, len(actions) - 1)
            action = np.clip(actions[index], -1.0, 1.0)
        observation, _, _, _, info = unwrapped.step(action)
        xy = np.asarray(observation, dtype=np.float64)
        path.append(xy)
        previous_target = target
        steps = step + 1
        if success_step is None and info["success"]:
            success_step = steps
        if success_step is not None and steps >= success_step + STEPS_AFTER_SUCCESS:
            break
    return EpisodeResult(
        maze=maze,
        task_id=task_id,
        seed=seed,
        success=success_step is not None,
        success_step=success_step,
        steps=steps,
        start=start,
        goal=goal,
        path=np.stack(path),
        plans=record.plans,
        plan_seconds=record.seconds,
        plan_waypoints=record.waypoints,
        settings=record.settings,
    )
