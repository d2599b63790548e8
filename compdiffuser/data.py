"""OGBench point-maze datasets, regenerated with OGBench's own procedure (method.md §1.1, §9.4).

``stitch``: every episode starts in a uniformly drawn free cell and heads for a cell exactly four BFS moves
away; ``navigate``: goals are drawn from the maze's non-corridor cells and redrawn whenever one is reached.
The point agent's oracle action is the unit vector toward OGBench's BFS subgoal plus ``N(0, noise^2)``,
clipped to ``[-1, 1]``. Files have OGBench's keys (``observations``, ``actions``, ``terminals``, ``qpos``,
``qvel``), so a downloaded OGBench ``.npz`` loads through the same code.

Usage::

    python -m compdiffuser.data generate --maze giant --kind stitch --seed 0 --out data/giant-stitch.npz
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from compdiffuser.mazes import Cell, MazeSpec, get_maze, make_env, seeded_global_numpy

DATASET_KEYS = ("observations", "actions", "terminals", "qpos", "qvel")
STITCH_GOAL_DISTANCE = 4


@dataclass(frozen=True)
class GenerationRecipe:
    """OGBench's generation flags for one dataset kind (its ``commands.sh`` for point mazes)."""

    episodes: int
    episode_steps: int
    noise: float = 0.5


RECIPES: dict[str, GenerationRecipe] = {
    "stitch": GenerationRecipe(episodes=5000, episode_steps=201),
    "navigate": GenerationRecipe(episodes=1000, episode_steps=1001),
}


def navigation_goal_cells(maze: MazeSpec) -> list[Cell]:
    """Free cells that are not straight corridor cells (OGBench's "vertex cells")."""
    grid = maze.grid
    cells = []
    for i, j in maze.free_cells:
        vertical_corridor = grid[i - 1, j] == 0 and grid[i + 1, j] == 0 and grid[i, j - 1] == 1 and grid[i, j + 1] == 1
        horizontal_corridor = (
            grid[i, j - 1] == 0 and grid[i, j + 1] == 0 and grid[i - 1, j] == 1 and grid[i + 1, j] == 1
        )
        if not (vertical_corridor or horizontal_corridor):
            cells.append((i, j))
    return cells


def generate(
    maze_name: str,
    kind: str = "stitch",
    seed: int = 0,
    episodes: int | None = None,
    episode_steps: int | None = None,
    noise: float | None = None,
    include_validation: bool = False,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Roll out OGBench's noisy oracle and return the flat dataset arrays.

    ``episodes`` defaults to OGBench's count for ``kind``; with ``include_validation`` the extra
    ``episodes // 10`` validation episodes are rolled out too and returned under ``val_*`` keys.
    The same arguments always give identical arrays.
    """
    recipe = _recipe(kind, episodes, episode_steps, noise)
    maze = get_maze(maze_name)
    total = recipe.episodes + (recipe.episodes // 10 if include_validation else 0)

    env = make_env(maze_name, terminate_at_goal=False, max_episode_steps=recipe.episode_steps)
    env.action_space.seed(seed)
    goal_cells = navigation_goal_cells(maze)
    rows: dict[str, list[np.ndarray]] = {key: [] for key in DATASET_KEYS}
    with seeded_global_numpy(seed):
        env.reset(seed=seed)  # seeds the env's own RNG (initial qvel draw) once
        for _ in tqdm(range(total), desc=f"{maze_name}-{kind}", unit="ep", disable=not progress):
            init, goal = _episode_cells(maze, kind, goal_cells)
            _roll_out(env, init, goal, kind, goal_cells, recipe.noise, rows)
    env.close()
    return _flat_arrays(rows, recipe.episodes * recipe.episode_steps, include_validation)


def _recipe(kind: str, episodes: int | None, episode_steps: int | None, noise: float | None) -> GenerationRecipe:
    """OGBench's recipe for ``kind`` with the arguments given in place of its defaults, checked."""
    if kind not in RECIPES:
        raise ValueError(f"kind: expected one of {sorted(RECIPES)}, got {kind!r}")
    recipe = RECIPES[kind]
    episodes = recipe.episodes if episodes is None else episodes
    episode_steps = recipe.episode_steps if episode_steps is None else episode_steps
    noise = recipe.noise if noise is None else noise
    if episodes < 1 or episode_steps < 2:
        raise ValueError(f"episodes and episode_steps: expected >= 1 and >= 2, got {episodes} and {episode_steps}")
    return GenerationRecipe(episodes, episode_steps, noise)


def _episode_cells(maze: MazeSpec, kind: str, goal_cells: list[Cell]) -> tuple[Cell, Cell]:
    """An episode's start and goal cells, drawn from the global NumPy RNG (OGBench's order of draws): a
    uniformly drawn free cell, and for ``stitch`` a cell four BFS moves from it, else a navigation goal."""
    init = maze.free_cells[np.random.randint(len(maze.free_cells))]
    if kind == "stitch":
        near = maze.cells_at_distance(init, STITCH_GOAL_DISTANCE)
        goal = near[np.random.randint(len(near))] if near else init
    else:
        goal = goal_cells[np.random.randint(len(goal_cells))]
    return init, goal


def _roll_out(env, init: Cell, goal: Cell, kind: str, goal_cells: list[Cell], noise: float, rows: dict) -> None:
    """One episode of the noisy oracle from ``init`` toward ``goal``, its steps appended to ``rows``: the unit
    vector toward OGBench's BFS subgoal plus ``N(0, noise^2)``, clipped; ``navigate`` redraws a reached goal."""
    unwrapped = env.unwrapped
    ob, _ = env.reset(options={"task_info": {"init_ij": init, "goal_ij": goal}})
    done = False
    while not done:
        xy = unwrapped.get_xy()
        subgoal, _ = unwrapped.get_oracle_subgoal(xy, unwrapped.cur_goal_xy)
        direction = subgoal - xy
        direction = direction / (np.linalg.norm(direction) + 1e-6)
        action = np.clip(direction + np.random.normal(0.0, noise, direction.shape), -1.0, 1.0)
        next_ob, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        if kind == "navigate" and info["success"]:
            unwrapped.set_goal(goal_cells[np.random.randint(len(goal_cells))])
        rows["observations"].append(ob)
        rows["actions"].append(action)
        rows["terminals"].append(done)
        rows["qpos"].append(info["prev_qpos"])
        rows["qvel"].append(info["prev_qvel"])
        ob = next_ob


def _flat_arrays(rows: dict[str, list[np.ndarray]], train_rows: int, include_validation: bool) -> dict[str, np.ndarray]:
    """The rolled-out steps as OGBench's arrays (float32, bool terminals): the first ``train_rows`` under
    OGBench's keys, the rest under ``val_*`` keys when validation episodes were rolled out."""
    out: dict[str, np.ndarray] = {}
    for key, values in rows.items():
        array = np.asarray(values, dtype=bool if key == "terminals" else np.float32)
        out[key] = array[:train_rows]
        if include_validation:
            out[f"val_{key}"] = array[train_rows:]
    return out


def save(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write OGBench-style files: ``PATH`` for training keys and ``PATH-val.npz`` for ``val_*`` keys."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    train = {k: v for k, v in arrays.items() if not k.startswith("val_")}
    val = {k[len("val_") :]: v for k, v in arrays.items() if k.startswith("val_")}
    if val:
        _save_atomically(path.with_name(path.stem + "-val.npz"), val)
    _save_atomically(path, train)  # last: a training file exists only once both are complete


def _save_atomically(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A stopped write leaves no half file behind (the trainer takes an existing file as complete)."""
    scratch = path.with_name(f".{os.getpid()}-{path.stem}.npz")
    np.savez_compressed(scratch, **arrays)
    os.replace(scratch, path)


def load(path: str | Path) -> dict[str, np.ndarray]:
    """Load an OGBench-format ``.npz`` (ours or a downloaded one) and check its keys and shapes."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset {path}: no such file")
    with np.load(path, allow_pickle=False) as archive:
        missing = [k for k in ("observations", "actions", "terminals") if k not in archive.files]
        if missing:
            raise ValueError(f"dataset {path}: expected keys {list(DATASET_KEYS)}, missing {missing}")
        arrays = {k: archive[k] for k in archive.files}
    rows = len(arrays["observations"])
    for key in ("actions", "terminals"):
        if len(arrays[key]) != rows:
            raise ValueError(f"dataset {path}: {key} has {len(arrays[key])} rows, observations {rows}")
    return arrays


def split_episodes(arrays: dict[str, np.ndarray], key: str = "observations") -> list[np.ndarray]:
    """Cut the flat ``key`` array at the terminal rows and drop each terminal row (method.md §1.2).

    A 201-step OGBench episode becomes 200 states, exactly as OGBench's ``load_dataset`` does with
    ``compact_dataset=False``.
    """
    terminals = np.asarray(arrays["terminals"], dtype=bool)
    ends = np.flatnonzero(terminals)
    if len(ends) == 0 or ends[-1] != len(terminals) - 1:
        raise ValueError("dataset: expected the last row to be terminal (OGBench episodes end on a terminal)")
    values = arrays[key]
    episodes, begin = [], 0
    for end in ends:
        episodes.append(values[begin:end])
        begin = end + 1
    return episodes


def default_dataset_path(maze: str, kind: str, seed: int, root: str | Path = "data") -> Path:
    return Path(root) / f"pointmaze-{maze}-{kind}-seed{seed}.npz"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.data", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    gen = commands.add_parser("generate", help="roll out OGBench's noisy oracle and write an .npz")
    gen.add_argument("--maze", required=True, choices=["medium", "large", "giant"])
    gen.add_argument("--kind", default="stitch", choices=sorted(RECIPES))
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--episodes", type=int, default=None, help="default: OGBench's count for the kind")
    gen.add_argument("--episode-steps", type=int, default=None, help="default: OGBench's length for the kind")
    gen.add_argument("--noise", type=float, default=None, help="action noise std (default 0.5)")
    gen.add_argument("--with-val", action="store_true", help="also write OGBench's validation split (-val.npz)")
    gen.add_argument("--out", type=Path, default=None, help="default: data/pointmaze-<maze>-<kind>-seed<seed>.npz")
    args = parser.parse_args(argv)

    out = args.out or default_dataset_path(args.maze, args.kind, args.seed)
    arrays = generate(
        args.maze,
        args.kind,
        seed=args.seed,
        episodes=args.episodes,
        episode_steps=args.episode_steps,
        noise=args.noise,
        include_validation=args.with_val,
    )
    save(out, arrays)
    episodes = int(arrays["terminals"].sum())
    print(f"wrote {out}: {episodes} episodes, {len(arrays['observations'])} rows", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
