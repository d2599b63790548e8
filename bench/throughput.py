"""Service throughput with dynamic batching on and off: requests/s and p99 latency for 1–16 clients.

    python -m bench.throughput [--model pointmaze-medium-stitch] [--seconds 15] [--clients 1 2 4 8 16]

Two servers run as separate processes, one batching (``--max-batch-requests 16``) and one not
(``--max-batch-requests 1``), alternately: for every client count, each server gets the same closed-loop
load (every client sends its next Plan as soon as the last one returns) for the same time. The last line
is the headline: requests/s with batching over without at 8 clients (target ≥ 2.5×), and whether p99 at
8 clients stays within 8 × the single-client p50 (no starvation).
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from bench import write_report
from client.client import PlannerClient
from compdiffuser.mazes import get_maze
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.throughput", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--model", default="pointmaze-medium-stitch")
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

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
        with PlannerClient(f"127.0.0.1:{servers['batching on'].port}", model=args.model) as probe:
            maze = probe.get_model().maze
        for clients in args.clients:
            for name, server in servers.items():
                time.sleep(0.5)  # let the other server's idle threads settle
                results[name].append(closed_loop(server.target, args.model, maze, clients, args.seconds))
    finally:
        for server in servers.values():
            server.stop()

    print(f"{args.model}, default plan settings, closed loop for {args.seconds:.0f} s per point")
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
    on8 = next((r for r in results["batching on"] if r["clients"] == 8), results["batching on"][-1])
    off8 = next(r for r in results["batching off"] if r["clients"] == on8["clients"])
    single = results["batching on"][0]["p50_s"]
    ratio = on8["requests_per_s"] / off8["requests_per_s"]
    fair = on8["p99_s"] <= 8 * single
    print(
        f"headline: batching gives {ratio:.2f}x the requests/s at {on8['clients']} clients (target >= 2.5); "
        f"p99 {on8['p99_s']:.3f} s {'<=' if fair else '>'} 8 x single-client p50 {8 * single:.3f} s"
    )
    write_report(args.json, {"model": args.model, "seconds": args.seconds, **results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
