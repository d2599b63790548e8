"""What the gRPC service adds to a plan: the same plans in process and through a server on loopback.

    python -m bench.service_overhead [--models models] [--repeats 20] [--json OUT.json]

The server runs as its own process (``python -m server``), as in production; calls alternate between the
in-process ``Planner`` and the ``PlannerClient`` with a short pause between them so that neither process's
idle compute threads spin while the other works. The last line is the headline: the p50 ratio
remote / in-process of each model's default plan (target ≤ 1.05).
"""

from __future__ import annotations

import statistics
import time

import torch

from bench import models_parser, write_report
from client.client import PlannerClient
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus
from compdiffuser.tasks import task_problem
from server.launch import ServerProcess

PAUSE_S = 0.3


def main(argv: list[str] | None = None) -> int:
    parser = models_parser("bench.service_overhead", __doc__, repeats=20)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())

    planners = [Planner.load(versions[-1]) for versions in find_model_dirs(args.models).values()]
    server = ServerProcess(args.models, metrics_port=None).start()
    port = server.port
    rows = []
    try:
        for planner in planners:
            start, goal = task_problem(planner.manifest.data, 1)
            with PlannerClient(f"127.0.0.1:{port}", model=planner.name, timeout=120, retries=0) as client:
                local_times, remote_times = [], []
                for call in (planner.plan, client.plan):  # warm-up both paths
                    call(start, goal, seed=0)
                for repeat in range(args.repeats):
                    for call, times in ((planner.plan, local_times), (client.plan, remote_times)):
                        time.sleep(PAUSE_S)
                        began = time.perf_counter()
                        call(start, goal, seed=repeat)
                        times.append(time.perf_counter() - began)
            local, remote = statistics.median(local_times), statistics.median(remote_times)
            rows.append(
                {"model": planner.name, "in_process_p50_s": local, "grpc_p50_s": remote, "ratio": remote / local}
            )
    finally:
        server.stop()

    print(f"{'model':<28} {'in-process p50 s':>17} {'gRPC p50 s':>11} {'ratio':>7}")
    for r in rows:
        print(f"{r['model']:<28} {r['in_process_p50_s']:>17.4f} {r['grpc_p50_s']:>11.4f} {r['ratio']:>7.3f}")
    worst = max(rows, key=lambda r: r["ratio"])
    print(f"headline: gRPC / in-process p50 ratio {worst['ratio']:.3f} (worst model: {worst['model']}; target <= 1.05)")
    write_report(args.json, {"repeats": args.repeats, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
