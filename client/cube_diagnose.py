"""Where a cube-single model fails: its plans or its actions.

    python -m client.cube_diagnose --model models/cube-single-play/v1 [--modes autoregressive gsc]

Three measurements, each against the play data's own validation split (``-val.npz``):

- actions: the inverse dynamics' error on validation pairs (RMSE per action dimension, beside the actions'
  spread), and whether it can *follow* a recorded episode: from the episode's own reset, act with
  ``invdyn(observed state, recorded next state)`` for 300 steps and report how far the cube ends from where
  the recording has it. Small errors here mean the actions are not what fails.
- chunks: one chunk planned between two recorded states one chunk apart around a recorded lift (problems
  from the training distribution: the model's own precision, without composition);
- plans: for the first plan of each of OGBench's five tasks (``--episodes`` resets each), where the gripper
  is when the planned cube leaves the table (the cube rises above 3 cm): its horizontal and vertical offset
  from the cube. In the play data that offset is a few millimetres (a grasp); a plan whose cube rises with
  the gripper centimetres away is not something any action can carry out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from compdiffuser import cube
from compdiffuser.cube_episodes import plan_seed
from compdiffuser.envs import get_env
from compdiffuser.envs.cube_single import CUBE_SINGLE
from compdiffuser.episodes import episode_seed
from compdiffuser.mazes import seeded_global_numpy
from compdiffuser.types import PlanOptions

LIFT_HEIGHT = 0.03  # metres: the cube rests at 0.02


def lift_offset(states: np.ndarray, fields) -> tuple[float, float, int] | None:
    """(xy offset, z offset, step) of the gripper from the cube when the cube first rises; None if it never does."""
    columns = cube.state_columns(fields)
    block = cube.world_xyz(states[:, columns["cube_pos"]])
    gripper = cube.world_xyz(states[:, columns["effector_pos"]])
    up = np.flatnonzero(block[:, 2] > LIFT_HEIGHT)
    if len(up) == 0 or up[0] == 0:
        return None
    t = int(up[0])
    return float(np.linalg.norm(gripper[t, :2] - block[t, :2])), float(abs(gripper[t, 2] - block[t, 2])), t


def diagnose_actions(planner, validation: dict, episodes: int = 2, steps: int = 300) -> dict:
    indices = np.asarray(planner.manifest.data.state_indices)
    observations, actions = validation["observations"], validation["actions"]
    terminal = np.asarray(validation["terminals"], dtype=bool)
    keep = ~terminal[:-1]  # no pair across two episodes
    predicted = planner.inverse_dynamics(observations[:-1, indices], observations[1:, indices])
    rmse = np.sqrt(((predicted - actions[:-1])[keep] ** 2).mean(axis=0))
    length = int(np.flatnonzero(terminal)[0]) + 1
    episodes = min(episodes, len(observations) // length)
    env = cube.make_env(mode="data_collection", max_episode_steps=length)
    follow = []
    try:
        for episode in range(episodes):
            seed = cube.episode_seed(validation["seed"], validation["first_episode"] + episode)
            env.action_space.seed(seed)
            with seeded_global_numpy(seed):
                observation, _ = env.reset(seed=seed)
            recorded = observations[episode * length : (episode + 1) * length]
            if not np.allclose(observation, recorded[0], atol=1e-5):
                raise SystemExit("the validation file does not match this dataset seed's resets (--seed)")
            for t in range(min(steps, length - 1)):
                action = planner.inverse_dynamics(observation[indices][None], recorded[t + 1][indices][None])[0]
                observation, *_ = env.unwrapped.step(action.astype(np.float64))
            moved = float(np.linalg.norm(cube.cube_xyz(recorded[t + 1]) - cube.cube_xyz(recorded[0])))
            error = float(np.linalg.norm(cube.cube_xyz(observation) - cube.cube_xyz(recorded[t + 1])))
            follow.append({"episode": episode, "steps": t + 1, "cube_error_m": error, "recorded_cube_moved_m": moved})
    finally:
        env.close()
    return {"invdyn_rmse": rmse.tolist(), "action_std": actions.std(axis=0).tolist(), "follow": follow}


def diagnose_plans(planner, modes: list[str], episodes: int, validation: dict, num_chunks: int | None = None) -> dict:
    indices = np.asarray(planner.manifest.data.state_indices)
    fields = planner.manifest.data.state_fields
    states = validation["observations"][:, indices]
    first = planner.plan(states[0], states[1], PlanOptions(num_chunks=num_chunks, route="off"), seed=0)
    horizon = len(first.trajectory)
    windows = [lift_offset(states[s : s + horizon], fields) for s in range(0, len(states) - horizon, 50)]
    windows = [w for w in windows if w]
    report = {
        "data": {
            "windows": len(windows),  # plan-long windows in which the cube leaves the table
            "xy_offset_m": float(np.median([w[0] for w in windows])) if windows else None,
            "z_offset_m": float(np.median([w[1] for w in windows])) if windows else None,
        }
    }
    env = cube.make_env(mode="task")
    try:
        for mode in modes:
            offsets = []
            for task in range(1, len(cube.TASK_NAMES) + 1):
                for episode in range(episodes):
                    seed = episode_seed(0, task, episode)
                    env.action_space.seed(seed)
                    observation, info = env.reset(seed=seed, options={"task_id": task})
                    start = observation[indices]
                    goal = cube.symmetric_goal(info["goal"][indices], start, fields)
                    options = PlanOptions(mode=mode, num_chunks=num_chunks, route="off")  # the composition itself
                    plan = planner.plan(start, goal, options, seed=plan_seed(seed, 0))
                    offsets.append(lift_offset(plan.trajectory, fields))
            lifted = [o for o in offsets if o]
            report[mode] = {
                "plans": len(offsets),
                "lift_the_cube": len(lifted),
                "xy_offset_m": float(np.median([o[0] for o in lifted])) if lifted else None,
                "z_offset_m": float(np.median([o[1] for o in lifted])) if lifted else None,
            }
    finally:
        env.close()
    return report


def diagnose_chunks(planner, validation: dict, problems: int = 20) -> dict:
    """One chunk between two recorded states one chunk apart, around a recorded lift: the model's own
    precision on problems from its training distribution (no composition, no long horizon)."""
    indices = np.asarray(planner.manifest.data.state_indices)
    fields = planner.manifest.data.state_fields
    states = validation["observations"][:, indices]
    horizon = planner.geometry.horizon
    found, offsets = 0, []
    for s in range(0, len(states) - horizon, 37):
        window = states[s : s + horizon]
        recorded = lift_offset(window, fields)
        if recorded is None or not 8 <= recorded[2] <= horizon - 8:  # a lift well inside the window
            continue
        found += 1
        plan = planner.plan(window[0], window[-1], PlanOptions(num_chunks=1, route="off"), seed=found)
        offsets.append((recorded, lift_offset(plan.trajectory, fields)))
        if found == problems:
            break
    planned = [p for _, p in offsets if p]
    return {
        "problems": found,
        "plans_that_lift": len(planned),
        "recorded_xy_offset_m": float(np.median([r[0] for r, _ in offsets])) if offsets else None,
        "recorded_z_offset_m": float(np.median([r[1] for r, _ in offsets])) if offsets else None,
        "xy_offset_m": float(np.median([p[0] for p in planned])) if planned else None,
        "z_offset_m": float(np.median([p[1] for p in planned])) if planned else None,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.cube_diagnose", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="a cube-single model version directory")
    parser.add_argument("--validation", type=Path, default=None, help="default: data/cube-single-play-seed<S>-val.npz")
    parser.add_argument("--modes", nargs="+", default=["autoregressive", "gsc"])
    parser.add_argument("--episodes", type=int, default=2, help="resets per task for the plan check")
    parser.add_argument("--num-chunks", type=int, default=None, help="chunks per plan (default: the model's)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: the CPUs available)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    import torch

    from compdiffuser.planner import Planner
    from compdiffuser.runtime import available_cpus

    torch.set_num_threads(args.threads or available_cpus())
    planner = Planner.load(args.model)
    data = planner.manifest.data
    if get_env(data.env) is not CUBE_SINGLE:  # a tool of this one family: it reads cube-single's play data
        parser.error(f"--model: expected a {CUBE_SINGLE.name} model, got env {data.env!r}")
    default = CUBE_SINGLE.dataset_path(data)
    path = args.validation or default.with_name(default.stem + "-val.npz")
    with np.load(path) as archive:
        validation = {k: archive[k] for k in ("observations", "actions", "terminals")}
    validation.update(seed=data.seed, first_episode=data.episodes)  # the validation episodes follow the training ones
    report = {
        "model": f"{planner.name} {planner.version}",
        "actions": diagnose_actions(planner, validation),
        "num_chunks": args.num_chunks,
        "plans": diagnose_plans(planner, args.modes, args.episodes, validation, args.num_chunks),
        "chunks": diagnose_chunks(planner, validation),
    }
    actions, plans = report["actions"], report["plans"]
    print(f"{report['model']}")
    print("inverse dynamics, validation RMSE per action dim:", np.round(actions["invdyn_rmse"], 3).tolist())
    print("  (the actions' std:", np.round(actions["action_std"], 3).tolist(), ")")
    for f in actions["follow"]:
        print(
            f"  following recorded episode {f['episode']} for {f['steps']} steps: cube "
            f"{f['cube_error_m'] * 1000:.1f} mm from the recording "
            f"(which moved it {f['recorded_cube_moved_m'] * 1000:.0f} mm)"
        )
    play = plans["data"]
    if play["windows"]:
        print(
            f"play data ({play['windows']} windows): gripper–cube offset when the cube leaves the table, "
            f"xy {play['xy_offset_m'] * 1000:.1f} mm, z {play['z_offset_m'] * 1000:.1f} mm (median)"
        )
    else:
        print("play data: the cube leaves the table in no plan-long window of the validation split")
    for mode in args.modes:
        m = plans[mode]
        if m["lift_the_cube"]:
            offsets = f"xy {m['xy_offset_m'] * 1000:.1f} mm, z {m['z_offset_m'] * 1000:.1f} mm (median)"
        else:
            offsets = "no plan lifts the cube"
        print(f"{mode}: {m['lift_the_cube']}/{m['plans']} first plans lift the cube; gripper–cube offset {offsets}")
    chunks = report["chunks"]
    if chunks["plans_that_lift"]:
        print(
            f"one chunk between recorded states around a lift ({chunks['problems']} problems): "
            f"{chunks['plans_that_lift']} plans lift the cube, gripper–cube offset xy "
            f"{chunks['xy_offset_m'] * 1000:.1f} mm, z {chunks['z_offset_m'] * 1000:.1f} mm (median; recorded "
            f"{chunks['recorded_xy_offset_m'] * 1000:.1f} and {chunks['recorded_z_offset_m'] * 1000:.1f} mm)"
        )
    else:
        print(f"one chunk between recorded states around a lift: {chunks['problems']} problems, no plan lifts the cube")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
