"""Pictures of plans over a maze: walls, the plan's chunks and merged trajectory, start and goal."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from compdiffuser.mazes import MAZE_UNIT, MazeSpec, cell_to_xy


def draw_maze(ax, maze: MazeSpec) -> None:
    """Wall blocks in grey, axes in world units, equal aspect."""
    half = MAZE_UNIT / 2
    for cell in maze.wall_cells():
        x, y = cell_to_xy(cell)
        ax.add_patch(Rectangle((x - half, y - half), MAZE_UNIT, MAZE_UNIT, color="0.35", linewidth=0))
    height, width = maze.grid.shape
    ax.set_xlim(-MAZE_UNIT - half, (width - 1) * MAZE_UNIT - MAZE_UNIT + half)
    ax.set_ylim(-MAZE_UNIT - half, (height - 1) * MAZE_UNIT - MAZE_UNIT + half)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_plan(
    maze: MazeSpec,
    trajectory: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    path: Path,
    chunks: np.ndarray | None = None,
    executed: np.ndarray | None = None,
    title: str = "",
    waypoints: np.ndarray | None = None,
) -> Path:
    """Write a PNG of one plan: chunks (thin, one colour each), the merged plan, the executed path, and the
    route's waypoints where the plan had a route."""
    fig, ax = plt.subplots(figsize=(maze.grid.shape[1] * 0.45 + 1, maze.grid.shape[0] * 0.45 + 0.6))
    draw_maze(ax, maze)
    if chunks is not None:
        colours = plt.cm.viridis(np.linspace(0, 1, len(chunks)))
        for chunk, colour in zip(chunks, colours, strict=True):
            ax.plot(chunk[:, 0], chunk[:, 1], color=colour, linewidth=0.8, alpha=0.6)
    ax.plot(trajectory[:, 0], trajectory[:, 1], color="tab:blue", linewidth=1.8, label="plan")
    if executed is not None:
        ax.plot(executed[:, 0], executed[:, 1], color="tab:orange", linewidth=1.4, linestyle="--", label="executed")
    if waypoints is not None and len(waypoints) > 2:
        ax.scatter(waypoints[1:-1, 0], waypoints[1:-1, 1], s=14, color="black", zorder=6, label="waypoints")
    ax.scatter(*start, s=60, color="tab:green", zorder=5, label="start")
    ax.scatter(*goal, s=90, marker="*", color="tab:red", zorder=5, label="goal")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
    if title:
        ax.set_title(title, fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
