"""What ``client.evaluate --batch-episodes K`` gains: one plan against K plans in one ``plan_batch`` pass,
the plain composition of one model and mode, side by side in one run.

    python -m bench.batched_episodes [--model models/pointmaze-giant-stitch/v1] [--mode autoregressive] [-k 8]

The K problems are the model's task 1 with the start nudged per problem (own seeds), as K episodes' first
plans would be. The last line is the headline: plans per second with K in one pass over one at a time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from bench import write_report
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus, machine_line, matmul_peak
from compdiffuser.tasks import task_problem


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.batched_episodes", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=Path("models/pointmaze-giant-stitch/v1"))
    parser.add_argument("--mode", default="autoregressive")
    parser.add_argument("--route", default="off")
    parser.add_argument("-k", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    print(machine_line(matmul_peak()))
    planner = Planner.load(args.model)
    settings = planner.settings(mode=args.mode, route=args.route)
    start, goal = task_problem(planner.manifest.data, 1)
    problems = [planner.problem(np.asarray(start) + 0.05 * i, goal, seed=i) for i in range(args.k)]
    planner.plan_batch(problems[:1], settings)  # warm-up
    seconds = {1: [], args.k: []}
    for _ in range(args.repeats):  # interleaved, so that the machine's drift hits both alike
        for n in seconds:
            began = time.perf_counter()
            planner.plan_batch(problems[:n], settings)
            seconds[n].append(time.perf_counter() - began)
    rates = {n: n / float(np.median(s)) for n, s in seconds.items()}
    print(f"{planner.name} {planner.version}: {settings}")
    for n, s in seconds.items():
        print(f"  {n} plan(s) in one pass: {np.median(s):.2f} s, {rates[n]:.3f} plans/s")
    print(f"headline: {args.k} plans in one pass give {rates[args.k] / rates[1]:.2f}x the plans per second of one")
    write_report(
        args.json,
        {
            "model": str(args.model),
            "settings": str(settings),
            "seconds": {str(n): s for n, s in seconds.items()},
            "rates": {str(n): r for n, r in rates.items()},
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
