"""Success against plan latency over candidates × denoising steps: the table a default is chosen from.

    python -m client.grid --model models/pointmaze-giant-stitch --candidates 1 5 10 40 --steps 10 20 50 \\
        --episodes-per-task 4 --seeds 0 --mode parallel --out results/pointmaze-giant-stitch/grid

Every cell is a full ``client.evaluate`` run (the same tasks, reset seeds and replanning for all cells,
so they are comparable) written to ``OUT/c<candidates>-s<steps>.json``; cells whose JSON already exists
are read instead of rerun, so an interrupted grid resumes. The markdown table (success % and plan p50 per
cell) is printed and written to ``OUT/table.md`` with the command.

Candidates and denoising steps are sampling options: on a model whose default route is ``direct`` (the route's
own polyline, nothing sampled) they are refused, so pass ``--route off`` (plain composition) or ``--route
segments`` (composed segments between the route's waypoints); the grid says so before it runs a cell.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from client.evaluate import ModelFacts, evaluate, resolve_model_dir
from compdiffuser.errors import PlanArgumentError
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus
from compdiffuser.types import PlanOptions


def table(cells: dict[tuple[int, int], dict], candidates: list[int], steps: list[int]) -> str:
    header = "| candidates \\ steps | " + " | ".join(str(k) for k in steps) + " |"
    lines = [header, "|---" * (len(steps) + 1) + "|"]
    for c in candidates:
        row = []
        for k in steps:
            report = cells[c, k]
            row.append(f"{report['success_mean']:.0f} % · {report['plan_latency_p50_s']:.2f} s")
        lines.append(f"| {c} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def cell_options(args: argparse.Namespace, candidates: int, steps: int) -> PlanOptions:
    """The plan options of one cell: its candidates and steps, the rest as the command line says."""
    return PlanOptions(
        num_chunks=args.num_chunks, mode=args.mode, num_candidates=candidates, denoise_steps=steps, route=args.route
    )


def run_cell(planner: Planner, facts: ModelFacts, args: argparse.Namespace, candidates: int, steps: int) -> dict:
    """One cell's evaluation report, read from ``OUT/c<candidates>-s<steps>.json`` where an earlier run wrote it."""
    path = args.out / f"c{candidates}-s{steps}.json"
    if path.exists():
        return json.loads(path.read_text())
    options = cell_options(args, candidates, steps)
    report = evaluate(
        planner, facts, args.seeds, args.episodes_per_task, options, tasks=args.tasks, progress=not args.no_progress
    )
    path.write_text(json.dumps(report, indent=2) + "\n")
    p50 = report["plan_latency_p50_s"]
    print(f"{candidates} candidates, {steps} steps: {report['success_mean']:.1f} %, p50 {p50:.3f} s")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.grid", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="models/<name> or models/<name>/<version>")
    parser.add_argument("--candidates", type=int, nargs="+", default=[1, 5, 10, 40])
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 20, 50])
    parser.add_argument("--episodes-per-task", type=int, default=4)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--tasks", type=int, nargs="+", default=None)
    parser.add_argument("--mode", default=None, help="composition mode (default: the model's)")
    parser.add_argument("--num-chunks", type=int, default=None)
    parser.add_argument(
        "--route",
        choices=("off", "segments", "direct"),
        default=None,
        help="default: the model's; where that is direct (which samples nothing, so refuses candidates and steps), "
        "pass --route off or --route segments",
    )
    parser.add_argument("--out", type=Path, required=True, help="directory for the cells' JSON and table.md")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())

    planner = Planner.load(resolve_model_dir(args.model))
    try:  # a refused option (a direct route's candidates, say) is told at once, not after the first cells
        planner.settings(cell_options(args, args.candidates[0], args.steps[0]))
    except PlanArgumentError as error:
        direct = "direct" in (args.route, planner.limits.route)
        hint = " (a direct route samples nothing: pass --route off or --route segments)" if direct else ""
        parser.error(f"{error}{hint}")
    facts = ModelFacts.of(planner)
    args.out.mkdir(parents=True, exist_ok=True)
    cells = {(c, k): run_cell(planner, facts, args, c, k) for c in args.candidates for k in args.steps}
    first = cells[args.candidates[0], args.steps[0]]
    command = "python -m client.grid " + " ".join(argv if argv is not None else sys.argv[1:])
    text = (
        f"{facts.name} {facts.version}, mode {first['mode']}, route {first.get('route', 'off')}, "
        f"n = {first['num_chunks']}, seeds {first['seeds']}, "
        f"{first['episodes_per_task']} episodes per task on tasks {sorted(int(t) for t in first['success_by_task'])}"
        f": success % · plan p50 on {torch.get_num_threads()} CPU threads\n\n"
        + table(cells, args.candidates, args.steps)
        + f"\n`{command}`\n"
    )
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
