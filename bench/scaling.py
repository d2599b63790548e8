"""Replicas behind the real HAProxy: throughput and p50/p99 at a fixed number of callers, 1, 2 and 3 replicas.

    python -m bench.scaling [--model pointmaze-large-stitch] [--replicas 1 2 3] [--callers 8] \\
        [--seconds 20] [--plans default gsc] [--json results/bench/scaling.json]

For every replica count, that many ``python -m server`` processes serve the one model (``--model``, its
latest version) behind ``haproxy`` running the compose stack's own ``docker/haproxy.cfg``
(``bench.replicas``); ``--callers`` closed-loop callers (each its own ``PlannerClient``, so its own
connection) plan through the proxy for ``--seconds``. Each replica gets ``--threads-per-replica`` torch
threads (default: the machine's CPUs divided by the replica count, at least one), so that every row uses
the same CPUs. ``--plans`` picks the workloads: ``default`` is the model's default request (the route),
``gsc`` plain composition in GSC (the compute-heavy plan). The last line is the headline: throughput with
the most replicas over one replica, per workload.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from bench import write_report
from bench.replicas import HAProxy, Replica, render_haproxy_config
from bench.throughput import closed_loop
from client.client import MAX_RETRIES, PlannerClient
from compdiffuser.checkpoint import find_model_dirs, read_manifest
from compdiffuser.runtime import available_cpus

WORKLOADS = {"default": {}, "gsc": {"route": "off", "mode": "gsc"}}


def one_model_repository(models: Path, name: str, into: Path) -> Path:
    """A repository holding only ``name`` (a link to its directory), so each replica loads one model."""
    source = (models / name).resolve()
    if not source.is_dir():
        raise SystemExit(f"--model: no {source}")
    (into / name).symlink_to(source, target_is_directory=True)
    return into


def measure_replicas(haproxy: str, scratch: Path, count: int, threads: int, args) -> list[dict]:
    """``count`` replicas of ``threads`` threads behind the proxy: one row per workload."""
    replicas = [Replica(scratch / "models", compute_threads=threads).start() for _ in range(count)]
    config = scratch / f"haproxy-{count}.cfg"
    config.write_text(render_haproxy_config(replicas))
    proxy = None
    rows = []
    try:
        for replica in replicas:
            status, body = replica.wait_until_answering()
            if status != 200:
                raise SystemExit(f"replica {replica.target} is not ready: {body}")
        proxy = HAProxy(haproxy, config)
        proxy.wait_for_states({f"r{i}": "UP" for i in range(count)})
        with PlannerClient(proxy.target, model=args.model) as probe:
            info = probe.get_model()
        served = find_model_dirs(scratch / "models")[info.name]
        data = next((read_manifest(d) for d in served if d.name == info.version), read_manifest(served[-1])).data
        for workload in args.plans:
            time.sleep(1.0)  # let the last row's threads settle
            before = [r.plans() for r in replicas]
            plan = WORKLOADS[workload]  # through the proxy, with the client's retries as a controller has them
            result = closed_loop(proxy.target, args.model, data, args.callers, args.seconds, plan, retries=MAX_RETRIES)
            share = [r.plans() - b for r, b in zip(replicas, before, strict=True)]
            rows.append({"replicas": count, "threads": threads, "plan": workload, **result, "per_replica": share})
            print(
                f"{count} replica(s) × {threads} thread(s), {workload}: {result['requests_per_s']:.2f} req/s, "
                f"p50 {result['p50_s']:.3f} s, p99 {result['p99_s']:.3f} s, per replica {share}",
                flush=True,
            )
    finally:
        if proxy is not None:
            proxy.stop()
        for replica in replicas:
            replica.stop()
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.scaling", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--model", default="pointmaze-large-stitch")
    parser.add_argument("--replicas", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--callers", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--plans", nargs="+", choices=sorted(WORKLOADS), default=["default", "gsc"])
    parser.add_argument("--threads-per-replica", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    haproxy = shutil.which("haproxy")
    if haproxy is None:
        raise SystemExit("haproxy is not installed (`apt-get install haproxy`)")
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as scratch:
        (Path(scratch) / "models").mkdir()
        one_model_repository(args.models, args.model, Path(scratch) / "models")
        for count in args.replicas:
            threads = args.threads_per_replica or max(1, available_cpus() // count)
            rows += measure_replicas(haproxy, Path(scratch), count, threads, args)
    cpus = available_cpus()
    print(
        f"\n{args.model}, {args.callers} closed-loop callers through haproxy, {args.seconds:.0f} s per row, {cpus} CPUs"
    )
    print(f"{'plan':>8} {'replicas':>8} {'threads':>7} | {'req/s':>7} {'p50 s':>7} {'p99 s':>7} | {'vs 1':>5} | errors")
    for row in rows:
        one = next(r for r in rows if r["plan"] == row["plan"] and r["replicas"] == rows[0]["replicas"])
        ratio = row["requests_per_s"] / one["requests_per_s"] if one["requests_per_s"] else float("nan")
        print(
            f"{row['plan']:>8} {row['replicas']:>8} {row['threads']:>7} | {row['requests_per_s']:>7.2f} "
            f"{row['p50_s']:>7.3f} {row['p99_s']:>7.3f} | {ratio:>5.2f} | {row['errors']}"
        )
    most = max(args.replicas)
    parts = []
    for workload in args.plans:
        base = next(r for r in rows if r["plan"] == workload and r["replicas"] == args.replicas[0])
        top = next(r for r in rows if r["plan"] == workload and r["replicas"] == most)
        parts.append(f"{workload} {top['requests_per_s'] / base['requests_per_s']:.2f}x")
    print(f"headline: {most} replicas over {args.replicas[0]} on {cpus} CPUs: " + ", ".join(parts))
    report = {"model": args.model, "callers": args.callers, "seconds": args.seconds, "cpus": cpus, "rows": rows}
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
