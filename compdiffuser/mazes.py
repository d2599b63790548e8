"""OGBench point-maze facts: maps, cell <-> xy geometry, the five evaluation tasks, and an env factory.

Every maze constant of the project lives here (method.md §9). The maps and tasks are checked against the
installed ``ogbench`` package in the tests, so a change upstream shows up as a failing test, not as a
silently different maze.
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property

import numpy as np

MAZE_UNIT = 4.0
"""Side of one maze cell in world units."""
MAZE_OFFSET = 4.0
"""Cell (i, j) has its centre at (MAZE_UNIT * j - MAZE_OFFSET, MAZE_UNIT * i - MAZE_OFFSET)."""
GOAL_TOLERANCE = 1.0
"""Point-agent success radius: ``||xy - goal|| <= 1.0`` (OGBench ``goal_tol`` for point)."""
RESET_NOISE = 1.0
"""OGBench adds ``U(-RESET_NOISE, RESET_NOISE) * MAZE_UNIT / 4`` per axis to task starts and goals."""
ACTION_SCALE = 0.2
"""The point env moves ``qpos += ACTION_SCALE * action`` per step."""
AGENT_RADIUS = 0.7

Cell = tuple[int, int]


@dataclass(frozen=True)
class MazeSpec:
    """One OGBench point maze.

    ``rows`` is the wall map from the top row down, ``1`` a wall and ``0`` free;
    ``tasks`` the five evaluation problems as ``(start_cell, goal_cell)``.
    """

    name: str
    rows: tuple[str, ...]
    tasks: tuple[tuple[Cell, Cell], ...]

    @cached_property
    def grid(self) -> np.ndarray:
        """(height, width) int array, 1 = wall."""
        return np.array([[int(c) for c in row] for row in self.rows], dtype=np.int64)

    @property
    def env_id(self) -> str:
        return f"pointmaze-{self.name}-v0"

    @cached_property
    def free_cells(self) -> tuple[Cell, ...]:
        """Free cells in row-major order (the order OGBench's data generator enumerates them in)."""
        height, width = self.grid.shape
        return tuple((i, j) for i in range(height) for j in range(width) if self.grid[i, j] == 0)

    def is_free(self, cell: Cell) -> bool:
        i, j = cell
        height, width = self.grid.shape
        return 0 <= i < height and 0 <= j < width and self.grid[i, j] == 0

    def bfs_distances(self, source: Cell) -> np.ndarray:
        """Shortest path length in cells from ``source`` to every cell (-1 = wall or unreachable)."""
        distance = np.full(self.grid.shape, -1, dtype=np.int64)
        distance[source] = 0
        queue = deque([source])
        while queue:
            i, j = queue.popleft()
            for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
                nxt = (i + di, j + dj)
                if self.is_free(nxt) and distance[nxt] == -1:
                    distance[nxt] = distance[i, j] + 1
                    queue.append(nxt)
        return distance

    def cells_at_distance(self, source: Cell, steps: int) -> list[Cell]:
        """Cells exactly ``steps`` BFS moves away, in the order BFS discovers them."""
        distance = self.bfs_distances(source)
        order: list[Cell] = []
        queue = deque([source])
        seen = {source}
        while queue:
            cell = queue.popleft()
            for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
                nxt = (cell[0] + di, cell[1] + dj)
                if self.is_free(nxt) and nxt not in seen:
                    seen.add(nxt)
                    queue.append(nxt)
                    if distance[nxt] == steps:
                        order.append(nxt)
        return order

    def task_xy(self, task_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free start and goal centres of evaluation task ``task_id`` (1-based, as in OGBench)."""
        if not 1 <= task_id <= len(self.tasks):
            raise ValueError(f"task_id: expected 1..{len(self.tasks)}, got {task_id}")
        start, goal = self.tasks[task_id - 1]
        return cell_to_xy(start), cell_to_xy(goal)

    def wall_cells(self) -> list[Cell]:
        height, width = self.grid.shape
        return [(i, j) for i in range(height) for j in range(width) if self.grid[i, j] == 1]

    def wall_depth(self, xy: np.ndarray) -> np.ndarray:
        """How far points (..., 2) lie inside a wall block (0 outside any): the distance to the block's edge.
        One grid lookup per point, so it scales to millions of points (``xy_in_wall`` loops over walls)."""
        shifted = np.asarray(xy, dtype=np.float64) + MAZE_OFFSET + 0.5 * MAZE_UNIT
        cell = np.floor(shifted / MAZE_UNIT).astype(np.int64)
        local = shifted - cell * MAZE_UNIT
        height, width = self.grid.shape
        i, j = np.clip(cell[..., 1], 0, height - 1), np.clip(cell[..., 0], 0, width - 1)
        outside_grid = (cell[..., 1] != i) | (cell[..., 0] != j)  # beyond the outer wall: inside it
        edge = np.minimum(local, MAZE_UNIT - local).min(axis=-1)
        return np.where((self.grid[i, j] == 1) & ~outside_grid, edge, np.where(outside_grid, MAZE_UNIT, 0.0))

    def xy_in_wall(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 2) lie inside a wall block grown by ``margin`` (e.g. the agent radius)."""
        xy = np.asarray(xy, dtype=np.float64)
        half = MAZE_UNIT / 2 + margin
        inside = np.zeros(xy.shape[:-1], dtype=bool)
        for cell in self.wall_cells():
            centre = cell_to_xy(cell)
            inside |= np.all(np.abs(xy - centre) < half, axis=-1)
        return inside


def cell_to_xy(cell: Cell) -> np.ndarray:
    """Centre of cell (i, j) in world coordinates: x follows the column j, y the row i."""
    i, j = cell
    return np.array([j * MAZE_UNIT - MAZE_OFFSET, i * MAZE_UNIT - MAZE_OFFSET], dtype=np.float64)


def xy_to_cell(xy: np.ndarray) -> Cell:
    """The cell containing world point ``xy`` (OGBench's rounding: truncation after a half-cell shift)."""
    x, y = float(xy[0]), float(xy[1])
    return int((y + MAZE_OFFSET + 0.5 * MAZE_UNIT) / MAZE_UNIT), int((x + MAZE_OFFSET + 0.5 * MAZE_UNIT) / MAZE_UNIT)


MAZES: dict[str, MazeSpec] = {
    "medium": MazeSpec(
        name="medium",
        rows=("11111111", "10011001", "10010001", "11000111", "10010001", "10100101", "10001001", "11111111"),
        tasks=(((1, 1), (6, 6)), ((6, 1), (1, 6)), ((5, 3), (4, 2)), ((6, 5), (6, 1)), ((2, 6), (1, 1))),
    ),
    "large": MazeSpec(
        name="large",
        rows=(
            "111111111111",
            "100001000001",
            "101101010101",
            "100000010001",
            "101111011101",
            "100101000001",
            "110101010111",
            "100100010001",
            "111111111111",
        ),
        tasks=(((1, 1), (7, 10)), ((5, 4), (7, 1)), ((7, 4), (1, 10)), ((3, 8), (5, 4)), ((1, 1), (5, 4))),
    ),
    "giant": MazeSpec(
        name="giant",
        rows=(
            "1111111111111111",
            "1010000001100001",
            "1010110101001101",
            "1000100100010001",
            "1011101111110101",
            "1000100010000101",
            "1110101001010111",
            "1000100100010001",
            "1010101111110101",
            "1011100010001101",
            "1000001000100001",
            "1111111111111111",
        ),
        tasks=(
            ((1, 1), (10, 14)),
            ((1, 14), (10, 1)),
            ((8, 14), (1, 1)),
            ((8, 3), (5, 12)),
            ((5, 9), (3, 8)),
        ),
    ),
}


def get_maze(name: str) -> MazeSpec:
    """Look up a maze by its short name (``medium``, ``large``, ``giant``)."""
    try:
        return MAZES[name]
    except KeyError:
        raise ValueError(f"maze: expected one of {sorted(MAZES)}, got {name!r}") from None


def make_env(maze: str, *, terminate_at_goal: bool = True, max_episode_steps: int | None = 1000):
    """Build the official OGBench MuJoCo env ``pointmaze-<maze>-v0``; ``max_episode_steps=None`` keeps the
    limit OGBench registers (1000). The episode runner steps ``env.unwrapped``, so no limit applies there."""
    import gymnasium
    import ogbench.locomaze  # noqa: F401  (registers the pointmaze ids with gymnasium)

    spec = get_maze(maze)
    kwargs = {"terminate_at_goal": terminate_at_goal}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gymnasium.make(spec.env_id, **kwargs)


_GLOBAL_NUMPY = threading.RLock()  # one seeded block at a time: episodes may reset on several threads


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """OGBench's maze env draws reset noise from NumPy's *global* RNG; seed it for a block, restore it after.
    The block holds a process-wide lock: two threads resetting at once (``client.lockstep``) would otherwise
    draw from each other's seeds."""
    with _GLOBAL_NUMPY:
        saved = np.random.get_state()
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(saved)
