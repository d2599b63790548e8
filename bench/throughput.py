"""Service throughput with dynamic batching on and off: requests/s and p99 latency for 1–16 clients.

    python -m bench.throughput [--model pointmaze-medium-stitch] [--plan composed] [--seconds 15]
                               [--clients 1 2 4 8 16]

Two servers run as separate processes, one batching (``--max-batch-requests 16``) and one not
(``--max-batch-requests 1``), alternately: for every client count, each server gets the same closed-loop
load (every client sends its next Plan as soon as the last one returns) for the same time. Before them,
the same plans in this process give the ceiling: one plan alone, and 8 plans in one batched pass (what
the network can do on these cores; batching cannot beat it). The last line is the headline: the served
rate at 8 callers as a share of that ceiling (target ≥ 0.85), one caller's rate as a share of one
in-process plan's (target ≥ 0.9), and whether p99 at 8 callers stays within 8 × the single-caller p50.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bench import write_report
from client.client import PlannerClient
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.mazes import get_maze
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus, machine_line, matmul_peak
from compdiffuser.types import PlanOptions
from server.launch import ServerProcess


def closed_loop(
    target: str, model: str, maze: str, clients: int, seconds: float, plan: dict | None = None, retries: int = 0
) -> dict:
    """``clients`` threads, each its own ``PlannerClient`` (its own connection), planning task 1 back to back
    for ``seconds`` (``plan``: options of every request; ``retries``: the client's gRPC retries, 0 so that
    every failure is counted). Seeds are fixed: caller i plans with seeds i·100000, i·100000 + 1, ..."""
    start, goal = get_maze(maze).task_xy(1)
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def client_loop(index: int) -> None:
        with PlannerClient(target, model=model, timeout=300, retries=retries) as client:
            seed = index * 100_000
            while time.monotonic() < stop_at:
                began = time.perf_counter()
                try:
                    client.plan(start, goal, seed=seed, return_chunks=False, **(plan or {}))
                except Exception as error:  # counted, reported
                    with lock:
                        errors.append(type(error).__name__)
                    continue
                with lock:
                    latencies.append(time.perf_counter() - began)
                seed += 1

    began = time.monotonic()
    threads = [threading.Thread(target=client_loop, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.monotonic() - began
    return {
        "clients": clients,
        "requests": len(latencies),
        "errors": len(errors),
        "requests_per_s": len(latencies) / elapsed,
        "p50_s": statistics.median(latencies) if latencies else float("nan"),
        "p99_s": float(np.percentile(latencies, 99)) if latencies else float("nan"),
    }


PLANS = {"composed": {"route": "off"}, "default": {}}


def in_process_ceiling(planner: Planner, maze: str, plan: dict, callers: int, repeats: int) -> dict:
    """What the network itself allows: one plan, and ``callers`` plans in one batched pass (what a perfect
    batching server would compute), in this process on the same threads; medians of ``repeats``,
    interleaved."""
    start, goal = get_maze(maze).task_xy(1)
    settings = planner.settings(PlanOptions.of(**plan))
    one = [planner.problem(start, goal, seed=0)]
    many = [planner.problem(start, goal, seed=i) for i in range(callers)]
    planner.plan_batch(one, settings, return_chunks=False)  # warm-up
    planner.plan_batch(many, settings, return_chunks=False)
    single, batched = [], []
    for _ in range(repeats):
        for problems, times in ((one, single), (many, batched)):
            began = time.perf_counter()
            planner.plan_batch(problems, settings, return_chunks=False)
            times.append(time.perf_counter() - began)
    one_s, many_s = statistics.median(single), statistics.median(batched)
    return {
        "callers": callers,
        "single_s": one_s,
        "batched_s": many_s,
        "single_per_s": 1.0 / one_s,
        "ceiling_per_s": callers / many_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.throughput", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--model", default="pointmaze-medium-stitch")
    parser.add_argument(
        "--plan",
        choices=tuple(PLANS),
        default="composed",
        help="composed: the route off, the model's composition settings (default); default: the "
        "model's own defaults (the route where it has a graph)",
    )
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--ceiling-callers", type=int, default=8, help="the batched in-process pass's plans")
    parser.add_argument("--ceiling-repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    plan = PLANS[args.plan]
    torch.set_num_threads(available_cpus())
    planner = Planner.load(find_model_dirs(args.models)[args.model][-1])
    maze = planner.manifest.data.maze

    servers = {
        "batching on": ServerProcess(
            args.models, "--max-batch-requests", "16", "--queue-size", "64", metrics_port=None
        ),
        "batching off": ServerProcess(
            args.models, "--max-batch-requests", "1", "--queue-size", "64", metrics_port=None
        ),
    }
    for server in servers.values():
        server.start()
    results: dict[str, list[dict]] = {name: [] for name in servers}
    try:
        time.sleep(0.5)
        ceiling = in_process_ceiling(planner, maze, plan, args.ceiling_callers, args.ceiling_repeats)
        for clients in args.clients:
            for name, server in servers.items():
                time.sleep(0.5)  # let the other server's idle threads settle
                results[name].append(closed_loop(server.target, args.model, maze, clients, args.seconds, plan))
    finally:
        for server in servers.values():
            server.stop()

    print(machine_line(matmul_peak()))
    print(f"{args.model}, {args.plan} plan, closed loop for {args.seconds:.0f} s per point")
    print(
        f"{'clients':>7} | {'on req/s':>9} {'on p50':>7} {'on p99':>7} | {'off req/s':>9} {'off p50':>7} "
        f"{'off p99':>7} | {'ratio':>6}"
    )
    for on, off in zip(results["batching on"], results["batching off"], strict=True):
        ratio = on["requests_per_s"] / off["requests_per_s"] if off["requests_per_s"] else float("nan")
        print(
            f"{on['clients']:>7} | {on['requests_per_s']:>9.2f} {on['p50_s']:>7.3f} {on['p99_s']:>7.3f} | "
            f"{off['requests_per_s']:>9.2f} {off['p50_s']:>7.3f} {off['p99_s']:>7.3f} | {ratio:>6.2f}"
        )
    k = ceiling["callers"]
    print(
        f"in process: 1 plan {ceiling['single_s']:.3f} s ({ceiling['single_per_s']:.2f}/s); {k} plans in one "
        f"pass {ceiling['batched_s']:.3f} s (ceiling {ceiling['ceiling_per_s']:.2f} plans/s)"
    )
    on = results["batching on"]
    single = on[0]
    at_k = next((r for r in on if r["clients"] == k), on[-1])
    off_k = next(r for r in results["batching off"] if r["clients"] == at_k["clients"])
    ceiling_ratio = at_k["requests_per_s"] / ceiling["ceiling_per_s"]
    single_ratio = single["requests_per_s"] / ceiling["single_per_s"] if single["clients"] == 1 else float("nan")
    fair = at_k["p99_s"] <= 8 * single["p50_s"]
    print(
        f"headline: {at_k['clients']} callers served {at_k['requests_per_s']:.2f}/s = {ceiling_ratio:.2f} x the "
        f"in-process ceiling (target >= 0.85); 1 caller {single['requests_per_s']:.2f}/s = {single_ratio:.2f} x "
        f"one in-process plan (target >= 0.9); p99 at {at_k['clients']} {at_k['p99_s']:.3f} s "
        f"{'<=' if fair else '>'} 8 x single p50 {8 * single['p50_s']:.3f} s; batching on/off "
        f"{at_k['requests_per_s'] / off_k['requests_per_s']:.2f}x"
    )
    write_report(
        args.json,
        {
            "model": args.model,
            "plan": args.plan,
            "seconds": args.seconds,
            "ceiling": ceiling,
            "ceiling_ratio": ceiling_ratio,
            "single_ratio": single_ratio,
            **results,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
