"""MuJoCo episodes on OGBench's cube-single tasks, driven by the planner's inverse-dynamics actions.

OGBench's evaluation for cube-single: five tasks (move the cube horizontally, vertically both ways, along
both diagonals), each reset with OGBench's noise, 200 steps, success once the cube's centre is within 4 cm
of the target (the episode ends there, as with OGBench's ``terminate_at_goal``). The goal handed to the
planner is the planned part of OGBench's goal observation (the cube at its target, the arm in its goal
pose); the start is the planned part of the current observation, read with the model's state indices
(``ModelInfo.state_indices``, ``manifest.data.state_of``).

The cube looks the same after a quarter turn and success ignores its yaw, so the goal's cube yaw is taken
as the quarter-turn equivalent nearest the cube's current yaw at every plan (``cube.symmetric_goal``): the
same goal, without regrasps to turn the cube to one particular face (OGBench's oracle places the cube the
same way).

The action is an effector command, not a position. Two controls:

- ``actions``: the plan's inverse-dynamics actions, one per env step (stride 1), open loop between plans;
- ``track``: closed loop, every step ``act(observed state, the plan's next frame)`` (the service's ``Act``,
  the same inverse dynamics from where the arm really is), so that the arm follows the plan in time.

Plans are redone from the observed state every ``CubeReplan.every`` steps and when a plan runs out, at most
``CubeReplan.max_replans`` times; with the replans spent, an arm whose plan has run out gets the zero command
(action 0 in every dimension).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from compdiffuser import cube
from compdiffuser.episodes import EpisodeResult, PlannerLike
from compdiffuser.errors import PlanArgumentError
from compdiffuser.mazes import seeded_global_numpy
from compdiffuser.types import PlanOptions, result_options

CUBE_MAX_STEPS = 200  # OGBench registers cube-single-v0 with 200 steps
CUBE_CONTROLS = ("actions", "track")


@dataclass(frozen=True)
class CubeReplan:
    """Replan from the observed state every ``every`` env steps or when the plan runs out, at most
    ``max_replans`` times in all (0: one open-loop plan); with ``drift`` (metres), also when the observed cube is
    farther than that from where the plan has it at this step (dropped, or pushed), at least ``drift_gap`` steps
    after the last plan. A replan the planner refuses is tried again ``drift_gap`` steps later (or ``every``, if
    sooner)."""

    every: int = 16
    max_replans: int = 20
    drift: float | None = None
    drift_gap: int = 8

    def __post_init__(self):
        if self.every < 1 or self.max_replans < 0:
            raise ValueError(f"replan: expected every >= 1 and max_replans >= 0, got {self.every}, {self.max_replans}")
        if self.drift is not None and not self.drift > 0:
            raise ValueError(f"replan.drift: expected metres > 0 or None, got {self.drift}")


@dataclass
class CubeEpisodeResult(EpisodeResult):
    """``EpisodeResult`` with the full observations kept: ``path`` holds planned states (``state_dim``)."""

    observations: np.ndarray | None = None
    goal_observation: np.ndarray | None = None


ROUTE_DRIFT = 0.03  # metres: a routed plan is redone when the cube strays this far from it (measured: 96.7 -> 99.3 %)


def replan_for(
    routed: bool, every: int | None = None, max_replans: int | None = None, drift: float | None = None
) -> CubeReplan:
    """The replanning a cube episode gets: by default a composed plan every 16 steps, and a route (which plans
    the whole task) only when it runs out or the cube strays ``ROUTE_DRIFT`` from it (replanning a route every
    16 steps re-attaches it mid-grasp: 4 of 10 against 10 of 10, docs/MANIPULATION.md). A setting given
    replaces its default (a drift of 0 turns drift replanning off): ``client.evaluate``'s flags; the demo and
    ``client.evaluate.run_model_episode`` give none."""
    base = CubeReplan(every=CUBE_MAX_STEPS, drift=ROUTE_DRIFT) if routed else CubeReplan()
    return CubeReplan(
        every=base.every if every is None else every,
        max_replans=base.max_replans if max_replans is None else max_replans,
        drift=base.drift if drift is None else (drift or None),
    )


def plan_seed(seed: int, plan: int) -> int:
    """The sampling seed of an episode's ``plan``-th plan: distinct across episodes and plans (consecutive
    episode seeds would otherwise share noise between plan k of one and plan 0 of the next)."""
    return int(np.random.SeedSequence([seed, plan]).generate_state(1)[0] % 2**31)


def check_fields(state_indices, state_fields) -> None:
    """A cube model the runner and its figures can drive: its state names the effector and the cube."""
    if len(state_indices) == 0:
        raise ValueError("state_indices: expected the observation indices of the planned state, got none")
    missing = {"effector_pos", "cube_pos"} - set(state_fields)
    if state_fields and missing:
        raise ValueError(f"state_fields: expected effector_pos and cube_pos among them, got {list(state_fields)}")


def run_cube_episode(
    planner: PlannerLike,
    state_indices,
    task_id: int,
    seed: int,
    options: PlanOptions | None = None,
    *,
    control: str = "actions",
    replan: CubeReplan | None = None,
    max_steps: int = CUBE_MAX_STEPS,
    env=None,
    fields=cube.DEFAULT_STATE,
    **overrides,
) -> CubeEpisodeResult:
    """Reset cube-single task ``task_id`` under ``seed``, plan with ``options`` from the planned part of the
    observation to that of the goal observation, and act with the plan's actions for up to ``max_steps``.
    ``fields``: the planned state's field names (the model's ``state_fields``), for the goal's cube yaw."""
    if control not in CUBE_CONTROLS:
        raise ValueError(
            f"control: expected one of {list(CUBE_CONTROLS)} for cube-single (its action is an effector command: "
            f"the plan's actions open loop, or the inverse dynamics toward the plan's next frame), got {control!r}"
        )
    if not 1 <= task_id <= len(cube.TASK_NAMES):
        raise ValueError(f"task_id: expected 1..{len(cube.TASK_NAMES)}, got {task_id}")
    indices = np.asarray(list(state_indices), dtype=np.int64)
    check_fields(indices, fields)
    options = PlanOptions.of(options, **overrides)
    replan = replan or CubeReplan()
    own_env = env is None
    env = cube.make_env(mode="task") if own_env else env
    try:
        env.action_space.seed(seed)
        with seeded_global_numpy(seed % 2**32):
            observation, info = env.reset(seed=seed, options={"task_id": task_id})
        unwrapped = env.unwrapped
        goal_observation = np.asarray(info["goal"], dtype=np.float64)
        goal = goal_observation[indices]
        observations = [np.asarray(observation, dtype=np.float64)]
        plans: list[tuple[int, np.ndarray]] = []
        seconds: list[float] = []
        settings: dict = {}
        refused: list[tuple[int, str]] = []  # (step, why) of replans the planner refused
        block = cube.state_columns(tuple(fields))["cube_pos"]
        actions, plan_step = np.zeros((0, 5)), 0
        frames = np.zeros((0, len(indices)))
        success_step: int | None = None
        steps = 0
        for step in range(max_steps):
            replans_left = len(plans) - 1 < replan.max_replans
            due = step - plan_step >= replan.every or step - plan_step >= len(actions)
            if plans and replan.drift is not None and step - plan_step >= replan.drift_gap:
                planned = cube.world_xyz(frames[min(step - plan_step, len(frames) - 1), block])
                due = (
                    due
                    or float(np.linalg.norm(cube.world_xyz(observations[-1][indices][block]) - planned)) > replan.drift
                )
            # a refused replan (a cube still falling is no start for a route) is tried again drift_gap steps later
            due = due and (not refused or step - refused[-1][0] >= min(replan.every, replan.drift_gap))
            if not plans or (due and replans_left):
                began = time.perf_counter()
                current = observations[-1][indices]
                target = cube.symmetric_goal(goal, current, fields)
                try:
                    result = planner.plan(current, target, options, seed=plan_seed(seed, len(plans)))
                except PlanArgumentError as error:  # no route from here (remote: InvalidArgument): keep the last plan
                    if not plans:
                        raise
                    refused.append((step, str(error)))
                    result = None
                else:
                    seconds.append(time.perf_counter() - began)
            else:
                result = None
            if result is not None:
                if not plans:
                    settings.update(
                        result_options(result),
                        replan_every=replan.every,
                        replan_drift=replan.drift,
                        control=control,
                        max_replans=replan.max_replans,
                    )
                if result.stride != 1:
                    raise ValueError(
                        f"plan: expected a stride-1 cube plan (one action per env step), got {result.stride}"
                    )
                plans.append((step, result.trajectory))
                actions, plan_step = np.asarray(result.actions, dtype=np.float64), step
                frames = np.asarray(result.trajectory, dtype=np.float64)
            if step - plan_step < len(actions) and control == "track":
                state = observations[-1][indices]
                action = np.clip(np.asarray(planner.act(state, frames[step - plan_step + 1]))[0], -1.0, 1.0)
            elif step - plan_step < len(actions):
                action = np.clip(actions[step - plan_step], -1.0, 1.0)
            else:  # the last plan ran out and no replans are left: the zero command
                action = np.zeros(actions.shape[1])
            observation, _, _, _, info = unwrapped.step(action)
            observations.append(np.asarray(observation, dtype=np.float64))
            steps = step + 1
            if info["success"]:
                success_step = steps
                break
        states = np.stack(observations)[:, indices]
        settings["refused_replans"] = len(refused)
        return CubeEpisodeResult(
            maze="cube-single",
            task_id=task_id,
            seed=seed,
            success=success_step is not None,
            success_step=success_step,
            steps=steps,
            start=states[0],
            goal=goal,
            path=states,
            plans=plans,
            plan_seconds=seconds,
            plan_waypoints=[None] * len(plans),
            settings=settings,
            observations=np.stack(observations),
            goal_observation=goal_observation,
        )
    finally:
        if own_env:
            env.close()
