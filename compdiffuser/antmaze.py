"""OGBench's antmaze-{medium,large,giant}-stitch datasets, regenerated with OGBench's own procedure.

OGBench's ``generate_locomaze.py`` with ``dataset_type=stitch`` for the ant (docs/ANTMAZE.md has the
sources): 5,000 training and 500 validation episodes of 201 steps in ``antmaze-<maze>-v0`` with
``terminate_at_goal=False``; each starts in a uniformly drawn free cell and heads for a cell exactly four BFS
moves away (the start itself where none is). At every step the expert (``compdiffuser.expert.ant``, SAC on
OGBench's ``online-ant-xy``) sees the ant's observation without its xy position and the unit direction
toward OGBench's BFS subgoal (``get_oracle_subgoal``), acts at temperature 0 (its mean action), and the
action gets ``N(0, 0.2^2)`` noise and is clipped to ``[-1, 1]``. Files have OGBench's keys:
``observations`` (29: qpos 15 + qvel 14), ``actions`` (8), ``terminals``, ``qpos`` and ``qvel`` (the state
before each step).

OGBench seeds once per dataset; we seed every episode from ``(seed, episode)`` (NumPy's global RNG, which
the start/goal draw, the env's position noise and the action noise come from, the env's own RNG and its
action space, which the reset's settling steps sample), so each episode is reproducible alone and the
generation is resumable and parallel (``compdiffuser.sharding``).

Usage::

    python -m compdiffuser.antmaze generate --maze giant --seed 0 --workers 2
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from compdiffuser import sharding
from compdiffuser.data import DATASET_KEYS, STITCH_GOAL_DISTANCE, split_episodes
from compdiffuser.mazes import Cell, MazeSpec, get_maze, seeded_global_numpy, xy_to_cell

MAZES = ("medium", "large", "giant")
OBSERVATION_DIM = 29  # qpos (15: xyz, quaternion, 8 joints) + qvel (14)
# The fields of the observation, by name: a model plans some of them in this order (``data.state``).
OBSERVATION_LAYOUT: dict[str, slice] = {
    "xy": slice(0, 2),
    "z": slice(2, 3),
    "quat": slice(3, 7),
    "joint_pos": slice(7, 15),
    "qvel": slice(15, 29),
}
PLANNED_FIELDS = ("xy",)  # what the reference plans for the ant (method.md §5.5), and our default
ACTION_DIM = 8
DEFAULT_EXPERT = Path("experts/online-ant-xy/v1")


@dataclass(frozen=True)
class StitchRecipe:
    """OGBench's flags for the ant's stitch datasets (``commands.sh``)."""

    episodes: int = 5000
    validation_episodes: int = 500
    episode_steps: int = 201
    noise: float = 0.2


def state_indices(fields) -> list[int]:
    """The observation indices of ``fields`` (names of ``OBSERVATION_LAYOUT``, ``xy`` first), in the order given."""
    fields = list(fields)
    unknown = [f for f in fields if f not in OBSERVATION_LAYOUT]
    if unknown:
        raise ValueError(f"data.state: expected names from {list(OBSERVATION_LAYOUT)}, got unknown {unknown}")
    if len(set(fields)) != len(fields) or not fields or fields[0] != "xy":
        raise ValueError(
            f"data.state: expected distinct fields beginning with 'xy' (the maze's walls and routes are "
            f"over it), got {fields}"
        )
    return [i for f in fields for i in range(OBSERVATION_LAYOUT[f].start, OBSERVATION_LAYOUT[f].stop)]


def env_id(maze: str) -> str:
    if maze not in MAZES:
        raise ValueError(f"maze: expected one of {list(MAZES)}, got {maze!r}")
    return f"antmaze-{maze}-v0"


def make_env(maze: str, *, terminate_at_goal: bool = True, max_episode_steps: int | None = 1000):
    """OGBench's ``antmaze-<maze>-v0``."""
    import gymnasium
    import ogbench.locomaze  # noqa: F401  (registers the maze envs)

    kwargs: dict = {"terminate_at_goal": terminate_at_goal}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gymnasium.make(env_id(maze), **kwargs)


def episode_seed(seed: int, episode: int) -> int:
    """The seed of one dataset episode: a fixed function of the dataset seed and the episode index."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def expert_observation(observation: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """What the expert sees: the observation without the xy position, then the unit direction (29)."""
    return np.concatenate([observation[2:], direction]).astype(np.float32)


class SubgoalCache:
    """``get_oracle_subgoal`` of one goal, memoised by start cell: OGBench's oracle runs a BFS over the whole
    maze on every call, and its answer depends only on the start and goal cells."""

    def __init__(self, unwrapped):
        self.unwrapped, self.goal_cell, self.subgoals = unwrapped, None, {}

    def __call__(self, xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
        u = self.unwrapped
        start, goal = u.xy_to_ij(xy), u.xy_to_ij(goal_xy)
        if goal != self.goal_cell:
            self.goal_cell, self.subgoals = goal, {}
        if start not in self.subgoals:
            self.subgoals[start] = u.get_oracle_subgoal(xy, goal_xy)[0]
        return self.subgoals[start]


def stitch_cells(maze: MazeSpec) -> tuple[Cell, Cell]:
    """A start cell uniform over the free cells and a goal exactly ``STITCH_GOAL_DISTANCE`` BFS moves away,
    drawn from NumPy's global RNG as OGBench does."""
    init = maze.free_cells[np.random.randint(len(maze.free_cells))]
    near = maze.cells_at_distance(init, STITCH_GOAL_DISTANCE)
    return init, (near[np.random.randint(len(near))] if near else init)


def episode_cells(maze_name: str, seed: int, episode: int) -> tuple[Cell, Cell]:
    """The start and goal cells of one dataset episode, drawn again from its seed (the files keep no goals)."""
    with seeded_global_numpy(episode_seed(seed, episode)):
        return stitch_cells(get_maze(maze_name))


def play_episode(env, actor, maze: MazeSpec, seed: int, recipe: StitchRecipe, subgoal: SubgoalCache) -> dict:
    """One stitch episode of ``recipe.episode_steps`` rows with OGBench's keys (the last row terminal)."""
    import torch

    rows: dict[str, list] = {key: [] for key in DATASET_KEYS}
    u = env.unwrapped
    np.random.seed(seed)
    init, goal = stitch_cells(maze)
    env.action_space.seed(seed)
    ob, _ = env.reset(seed=seed, options={"task_info": {"init_ij": init, "goal_ij": goal}})
    for step in range(recipe.episode_steps):
        xy = u.get_xy()
        direction = subgoal(xy, u.cur_goal_xy) - xy
        direction = direction / (np.linalg.norm(direction) + 1e-6)
        seen = torch.from_numpy(expert_observation(ob, direction))[None]
        action = actor.act(seen, deterministic=True)[0].numpy().astype(np.float64)
        action = np.clip(action + np.random.normal(0.0, recipe.noise, action.shape), -1.0, 1.0)
        next_ob, _, _, _, info = env.step(action)
        rows["observations"].append(ob)
        rows["actions"].append(action)
        rows["terminals"].append(step == recipe.episode_steps - 1)
        rows["qpos"].append(info["prev_qpos"])
        rows["qvel"].append(info["prev_qvel"])
        ob = next_ob
    return {k: np.asarray(v, dtype=bool if k == "terminals" else np.float32) for k, v in rows.items()}


def play_episodes(maze_name: str, seed: int, expert: str, recipe: StitchRecipe, episodes: range) -> dict:
    """Episodes ``episodes`` (indices) of the dataset with seed ``seed``, concatenated (a shard's worth)."""
    import torch

    from compdiffuser.expert.ant import load_expert

    torch.set_num_threads(1)  # one process per core; the actor is three small matmuls a step
    actor = load_expert(Path(expert))
    env = make_env(maze_name, terminate_at_goal=False, max_episode_steps=recipe.episode_steps)
    maze, subgoal = get_maze(maze_name), SubgoalCache(env.unwrapped)
    saved = np.random.get_state()
    try:
        parts = [play_episode(env, actor, maze, episode_seed(seed, e), recipe, subgoal) for e in episodes]
    finally:
        np.random.set_state(saved)
        env.close()
    return {k: np.concatenate([p[k] for p in parts]) for k in DATASET_KEYS}


def dataset_name(maze: str) -> str:
    return f"antmaze-{maze}-stitch"


def default_dataset_path(maze: str, seed: int, root: str | Path = "data") -> Path:
    return Path(root) / f"{dataset_name(maze)}-seed{seed}.npz"


def generate(
    maze: str, seed: int, out: Path, expert: Path = DEFAULT_EXPERT, recipe: StitchRecipe = StitchRecipe(), workers=1
) -> dict[str, np.ndarray]:
    """Generate (or finish generating) one stitch dataset into ``out`` and ``out``-val.npz, resumably."""
    from compdiffuser.checkpoint import sha256_file

    expert = Path(expert)
    settings = {
        "env": env_id(maze),
        "seed": seed,
        "expert_sha256": sha256_file(expert / "actor.safetensors"),
        **asdict(recipe),
    }
    plan = sharding.ShardPlan(
        dataset_name(maze), settings, recipe.episodes, recipe.validation_episodes, recipe.episode_steps
    )
    play = functools.partial(play_episodes, maze, seed, str(expert), recipe)
    return sharding.generate(plan, play, out, workers=workers)


def goal_cell_reached(arrays: dict[str, np.ndarray], maze: str, seed: int, first_episode: int = 0) -> np.ndarray:
    """Per episode, whether the ant entered its goal cell (4 BFS moves from the start) within the episode."""
    reached = []
    for offset, episode in enumerate(split_episodes(arrays)):
        _, goal = episode_cells(maze, seed, first_episode + offset)
        reached.append(any(xy_to_cell(xy) == goal for xy in episode[:, :2]))
    return np.asarray(reached)


def describe(arrays: dict[str, np.ndarray], maze: str, seed: int) -> str:
    """A line of facts: episodes, rows, the share that reached their goal cell."""
    reached = goal_cell_reached(arrays, maze, seed)
    return f"{len(reached)} episodes, {len(arrays['observations'])} rows, {reached.mean():.1%} entered their goal cell"


def plot_coverage(arrays: dict[str, np.ndarray], maze: str, out: Path, title: str) -> Path:
    """The dataset's xy states over the maze: a log-scaled 2-D histogram in 0.5-unit bins above the walls."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from compdiffuser.plots import draw_maze

    spec = get_maze(maze)
    fig, ax = plt.subplots(figsize=(1.0 + 0.45 * spec.grid.shape[1], 0.8 + 0.45 * spec.grid.shape[0]))
    draw_maze(ax, spec)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    xy = arrays["observations"][:, :2]
    bins = (np.arange(x0, x1 + 0.5, 0.5), np.arange(y0, y1 + 0.5, 0.5))
    counts, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins)
    mesh = ax.pcolormesh(xe, ye, np.ma.masked_equal(counts.T, 0), norm=LogNorm(), cmap="viridis", zorder=2)
    fig.colorbar(mesh, ax=ax, fraction=0.03, label="states per 0.5 × 0.5 bin")
    ax.set_title(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.antmaze", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    gen = commands.add_parser("generate", help="roll out the ant expert and write an .npz (resumable)")
    gen.add_argument("--maze", required=True, choices=MAZES)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--episodes", type=int, default=StitchRecipe.episodes, help="training episodes (OGBench 5000)")
    gen.add_argument("--validation-episodes", type=int, default=StitchRecipe.validation_episodes)
    gen.add_argument("--expert", type=Path, default=DEFAULT_EXPERT)
    gen.add_argument("--workers", type=int, default=1, help="processes (episodes are independent)")
    gen.add_argument("--out", type=Path, default=None, help="default: data/antmaze-<maze>-stitch-seed<seed>.npz")
    figure = commands.add_parser("figure", help="draw a dataset's xy coverage over its maze")
    figure.add_argument("--maze", required=True, choices=MAZES)
    figure.add_argument("--seed", type=int, default=0)
    figure.add_argument("--data", type=Path, default=None, help="default: the generate command's --out default")
    figure.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "figure":
        from compdiffuser.data import load

        arrays = load(args.data or default_dataset_path(args.maze, args.seed))
        plot_coverage(
            arrays, args.maze, args.out, f"{dataset_name(args.maze)}: {describe(arrays, args.maze, args.seed)}"
        )
        return 0
    out = args.out or default_dataset_path(args.maze, args.seed)
    recipe = StitchRecipe(episodes=args.episodes, validation_episodes=args.validation_episodes)
    start = time.perf_counter()
    arrays = generate(args.maze, args.seed, out, args.expert, recipe, workers=args.workers)
    print(
        f"wrote {out}: {describe(arrays, args.maze, args.seed)} ({time.perf_counter() - start:.0f} s)", file=sys.stderr
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
