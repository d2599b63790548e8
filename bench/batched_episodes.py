"""What ``client.evaluate --batch-episodes K`` gains: one plan against K plans in one ``plan_batch`` pass,
the plain composition of one model and mode, side by side in one run.

    python -m bench.batched_episodes [--model models/pointmaze-giant-stitch/v1] [--mode autoregressive] [-k 8]

The K problems are the model's task 1 with the start nudged per problem (own seeds), as K episodes' first
plans would be. The last line is the headline: plans per second with K in one pass over one at a time.

``--chunk-counts 8 6 4 2`` gives the K problems those chunk counts in turn, as episodes out of step replan
with fewer chunks, and times them also as one pass per count (how plans were batched before a pass could
hold several counts) beside the one pass that holds them all.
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
    parser.add_argument("--chunk-counts", type=int, nargs="+", default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    print(machine_line(matmul_peak()))
    planner = Planner.load(args.model)
    settings = planner.settings(mode=args.mode, route=args.route)
    start, goal = task_problem(planner.manifest.data, 1)
    problems = [planner.problem(np.asarray(start) + 0.05 * i, goal, seed=i) for i in range(args.k)]
    if args.chunk_counts:
        counts = [args.chunk_counts[i % len(args.chunk_counts)] for i in range(args.k)]
        per = [planner.settings(mode=args.mode, route=args.route, num_chunks=n) for n in counts]
    else:
        per = [settings] * args.k

    def one_pass(indices: list[int]) -> None:
        planner.plan_batch([problems[i] for i in indices], [per[i] for i in indices])

    def per_count() -> None:  # one pass per distinct chunk count
        for n in sorted({s.num_chunks for s in per}, reverse=True):
            one_pass([i for i in range(args.k) if per[i].num_chunks == n])

    # key: (label, plans, how); the first is the reference, the second the one pass of all K
    every = (f"{args.k} plans in one pass", args.k, lambda: one_pass(list(range(args.k))))
    if args.chunk_counts:
        ways = {"per_count": ("one pass per chunk count", args.k, per_count), "one_pass": every}
    else:
        ways = {"1": ("1 plan in one pass", 1, lambda: one_pass([0])), str(args.k): every}
    one_pass([0])  # warm-up
    seconds: dict[str, list[float]] = {key: [] for key in ways}
    for _ in range(args.repeats):  # interleaved, so that the machine's drift hits both alike
        for key, (_, _, way) in ways.items():
            began = time.perf_counter()
            way()
            seconds[key].append(time.perf_counter() - began)
    rates = {key: ways[key][1] / float(np.median(s)) for key, s in seconds.items()}
    print(f"{planner.name} {planner.version}: {settings}" + (f", chunk counts {counts}" if args.chunk_counts else ""))
    for key, s in seconds.items():
        print(f"  {ways[key][0]}: {np.median(s):.2f} s, {rates[key]:.3f} plans/s")
    first, last = list(rates)
    what = f"of {len(set(counts))} chunk counts " if args.chunk_counts else ""
    than = "one pass per count" if args.chunk_counts else "one"
    ratio = rates[last] / rates[first]
    print(f"headline: {args.k} plans {what}in one pass give {ratio:.2f}x the plans per second of {than}")
    write_report(
        args.json,
        {
            "model": str(args.model),
            "settings": str(settings),
            "chunk_counts": counts if args.chunk_counts else None,
            "seconds": seconds,
            "rates": rates,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
