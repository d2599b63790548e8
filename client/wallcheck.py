"""How often a model's plans pass through a wall, without running episodes: a fast proxy for success.

    python -m client.wallcheck --model models/pointmaze-giant-stitch --modes gsc parallel \\
        --cell-distances 6:3 10:4 --problems 60 --tasks --json OUT.json

Each row plans ``--problems`` start/goal pairs and reports the share of chosen (merged) plans with at least
one point inside a wall block (every plan segment is checked at 4 points, so a jump across a wall counts),
and the mean share of such points. Rows:

- ``d<D>:n<N>``: random pairs of free cells ``D`` BFS steps apart, planned with ``N`` chunks; start and goal
  are the cell centres plus OGBench's reset noise U(-1, 1) per axis. Short rows isolate how well the model
  composes a few chunks; long ones how the composition holds up.
- ``task<K>`` (with ``--tasks``): OGBench task K's start and goal cells, the same noise, and the model's
  default chunk count (or ``--num-chunks``).

With ``--route segments`` (also what a model whose default route is ``direct`` plans: a row's mode and chunk
count ask for a composition) every plan composes its segments along the model's route graph
(compdiffuser.routes); ``--route direct`` is refused, since its plans have no chunks to count.
``--route-spacings S ...`` repeats every row with the waypoints S env steps of route cost apart per chunk
(rows labelled ``<row>@s<S>``), which is how the spacing in a manifest is chosen.

Problems are drawn from ``--seed``, so two models (or two training snapshots) see the same problems.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from client.evaluate import resolve_model_dir
from compdiffuser.episodes import densify
from compdiffuser.mazes import MazeSpec, cell_to_xy
from compdiffuser.planner import PlanArgumentError, Planner
from compdiffuser.runtime import available_cpus

RESET_NOISE = 1.0  # OGBench's per-axis reset noise, unit / 4 (method.md §9.3)
SUBSTEPS = 4  # points checked per plan segment, so a jump across a wall between two clear frames counts


def parse_row(text: str) -> tuple[int, int]:
    """``"D:N"`` -> (cell distance, chunks)."""
    try:
        distance, chunks = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DISTANCE:CHUNKS such as 6:3, got {text!r}") from None
    if distance < 1 or chunks < 1:
        raise argparse.ArgumentTypeError(f"expected DISTANCE >= 1 and CHUNKS >= 1, got {text!r}")
    return distance, chunks


def cell_pairs(maze: MazeSpec, distance: int, count: int, rng: np.random.Generator) -> list[tuple]:
    """``count`` (start cell, goal cell) pairs exactly ``distance`` BFS steps apart, drawn with replacement."""
    pairs = [(a, b) for a in maze.free_cells for b in maze.cells_at_distance(a, distance)]
    if not pairs:
        raise SystemExit(f"--cell-distances: no two free cells of the {maze.name} maze are {distance} steps apart")
    return [pairs[i] for i in rng.integers(len(pairs), size=count)]


def noisy(cell: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    return cell_to_xy(cell) + rng.uniform(-RESET_NOISE, RESET_NOISE, size=2)


def check_row(planner: Planner, maze: MazeSpec, pairs: list[tuple], chunks: int | None, mode: str, **settings) -> dict:
    """Plan every pair and measure the wall frames of the chosen merged plans."""
    rng = np.random.default_rng(len(pairs) * 7919 + (chunks or 0))  # noise and sampling seeds, fixed per row
    crossed, shares, latencies = [], [], []
    for index, (start_cell, goal_cell) in enumerate(pairs):
        start, goal = noisy(start_cell, rng), noisy(goal_cell, rng)
        began = time.perf_counter()
        result = planner.plan(start, goal, num_chunks=chunks, mode=mode, seed=index, return_chunks=False, **settings)
        latencies.append(time.perf_counter() - began)
        inside = maze.xy_in_wall(densify(result.trajectory, SUBSTEPS))
        crossed.append(bool(inside.any()))
        shares.append(float(inside.mean()))
    return {
        "problems": len(pairs),
        "crossing_pct": 100.0 * float(np.mean(crossed)),
        "wall_frames_pct": 100.0 * float(np.mean(shares)),
        "plan_p50_s": float(np.median(latencies)),
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m client.wallcheck", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="models/<name> or models/<name>/<version>")
    parser.add_argument("--modes", nargs="+", default=None, help="composition modes (default: the model's)")
    parser.add_argument("--cell-distances", type=parse_row, nargs="*", default=[], metavar="D:N")
    parser.add_argument("--tasks", action="store_true", help="add one row per OGBench task")
    parser.add_argument("--num-chunks", type=int, default=None, help="chunks for the task rows")
    parser.add_argument("--problems", type=int, default=60, help="problems per row")
    parser.add_argument("--num-candidates", type=int, default=None)
    parser.add_argument("--denoise-steps", type=int, default=None)
    parser.add_argument("--obstacle-guidance", type=float, default=None, help="map-aware planning weight in [0, 1]")
    parser.add_argument("--route", choices=("off", "segments", "direct"), default=None, help="default: the model's")
    parser.add_argument(
        "--route-spacings", type=float, nargs="+", default=None, help="waypoint spacings to compare (env steps)"
    )
    parser.add_argument("--seed", type=int, default=0, help="draws the problems")
    parser.add_argument("--json", type=Path, default=None)
    return parser


def problem_rows(args: argparse.Namespace, maze) -> list[tuple[str, list[tuple], int | None, float | None]]:
    """(label, problems, chunks, route spacing) of every row: cell-distance rows, task rows, per spacing."""
    rng = np.random.default_rng(args.seed)
    rows: list[tuple[str, list[tuple], int | None]] = [
        (f"d{d}:n{n}", cell_pairs(maze, d, args.problems, rng), n) for d, n in args.cell_distances
    ]
    if args.tasks:
        for task in range(1, len(maze.tasks) + 1):
            rows.append((f"task{task}", [maze.tasks[task - 1]] * args.problems, args.num_chunks))
    if not args.route_spacings:
        return [(label, pairs, chunks, None) for label, pairs, chunks in rows]
    return [
        (f"{label}@s{spacing:g}", pairs, chunks, spacing)
        for spacing in args.route_spacings
        for label, pairs, chunks in rows
    ]


def print_table(report: dict, modes: list, labels: list[str], problems: int) -> None:
    print(f"{report['model']} {report['version']}: % of plans through a wall ({problems} problems per row)")
    print("| mode | " + " | ".join(labels) + " |")
    print("|---" * (len(labels) + 1) + "|")
    for mode in modes:
        cells = [f"{report['rows'][mode][label]['crossing_pct']:.0f}" for label in labels]
        print(f"| {mode} | " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    if args.problems < 1:
        parser.error(f"--problems: expected at least 1, got {args.problems}")
    if not args.cell_distances and not args.tasks:
        parser.error("nothing to check: give --cell-distances D:N ... and/or --tasks")

    planner = Planner.load(resolve_model_dir(args.model))
    maze = planner.env.walls(planner.manifest.data)
    if maze is None:
        parser.error(f"--model: expected a model of a maze (walls to cross), got env {planner.manifest.data.env!r}")
    modes = args.modes or [planner.limits_under().default_mode]
    settings = {
        "num_candidates": args.num_candidates,
        "denoise_steps": args.denoise_steps,
        "obstacle_guidance": args.obstacle_guidance,
        "route": args.route,
    }
    if args.route_spacings is not None and any(s <= 0 for s in args.route_spacings):
        parser.error(f"--route-spacings: expected numbers > 0, got {args.route_spacings}")
    try:  # every setting through the planner's own validation, before any sampling
        for mode in modes:
            for _, chunks in args.cell_distances:
                planner.settings(num_chunks=chunks, mode=mode, **settings)
            planner.settings(num_chunks=args.num_chunks, mode=mode, **settings)
    except PlanArgumentError as error:
        parser.error(str(error))

    rows = problem_rows(args, maze)

    report = {
        "model": planner.name,
        "version": planner.version,
        "seed": args.seed,
        "settings": {k: v for k, v in settings.items() if v is not None},
        "command": "python -m client.wallcheck " + " ".join(argv if argv is not None else sys.argv[1:]),
        "rows": {},
    }
    defaults = planner.limits
    work = [(mode, row) for mode in modes for row in rows]
    for mode, (label, pairs, chunks, spacing) in tqdm(work, desc="wallcheck", unit="row"):
        planner.limits = defaults if spacing is None else defaults.model_copy(update={"route_spacing": spacing})
        report["rows"].setdefault(mode, {})[label] = check_row(planner, maze, pairs, chunks, mode, **settings)
    planner.limits = defaults

    print_table(report, modes, [row[0] for row in rows], args.problems)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
