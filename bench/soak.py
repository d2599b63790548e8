"""Soak run: mixed traffic against a real server process for a long time, with a hot reload halfway.

    python -m bench.soak --minutes 30 [--models models] [--clients 4] [--json out/soak.json]

The models are copied to a scratch repository, and a server is started on it. Each client then loops
over a random mix of calls:

- 70 % valid plans, with random modes, chunk counts, candidates and step counts within the limits;
- 10 % invalid plans: wrong lengths, NaN, an unknown model, or too many chunks;
- 10 % ListModels / GetModel;
- 10 % health checks.

Halfway through, a new version of one model is written into the scratch repository (a copy of the
served one under another version name) and ReloadModels is called, so requests keep running across
the swap.

The report gives requests served per call and status code, plan latency p50 / p99, and the server's
RSS and thread count at the start, at their peak and at the end. The last line is the headline. The
run exits 1 if any call got a status other than the expected ones: OK, and INVALID_ARGUMENT or
NOT_FOUND for the bad requests. It is not part of CI; docs/RELIABILITY.md quotes its latest report.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import shutil
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench import write_report
from client.client import PlannerClient, PlannerError
from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import find_model_dirs, read_manifest
from compdiffuser.tasks import task_count, task_problem
from compdiffuser.types import PlanOptions
from server.launch import ServerProcess

EXPECTED = {"plan": {"OK"}, "bad_plan": {"INVALID_ARGUMENT", "NOT_FOUND"}, "query": {"OK"}, "health": {"OK"}}


def proc_status(pid: int) -> dict[str, int]:
    text = Path(f"/proc/{pid}/status").read_text()
    return {key: int(re.search(rf"^{key}:\s+(\d+)", text, re.M).group(1)) for key in ("VmRSS", "Threads")}


def add_version(repository: Path, name: str) -> str:
    """Copy the newest version of ``name`` to a new version directory; returns its version name."""
    source = find_model_dirs(repository)[name][-1]
    version = f"{source.name}-soak"
    target = source.parent / version
    shutil.copytree(source, target)
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["version"] = version
    (target / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return version


def one_call(client: PlannerClient, rng: random.Random, models: dict) -> tuple[str, str, float | None]:
    """One random call of the mix: 70 % plans, 10 % malformed plans, 10 % model queries, 10 % health."""
    name = rng.choice(sorted(models))
    tasks, arch, planning = models[name]
    start, goal = tasks[rng.randint(1, len(tasks)) - 1]
    roll = rng.random()
    kind = "plan" if roll < 0.7 else "bad_plan" if roll < 0.8 else "query" if roll < 0.9 else "health"
    latency = None
    try:
        if kind == "plan":
            options = PlanOptions(
                route="off",  # plain composition: its chunk counts (a route plan's count per segment)
                mode=rng.choice(sorted(arch.modes)) if arch.composes else None,
                num_chunks=rng.randint(1, planning.default_num_chunks + 2),
                num_candidates=rng.choice([1, 5, 10]) if arch.composes else 1,
                denoise_steps=rng.choice([5, 10, 20]),
            )
            result = client.plan(start, goal, options, model=name, seed=rng.randrange(2**32), return_chunks=False)
            latency = result.timings["total_s"]
        elif kind == "bad_plan":
            bad = rng.choice(
                [
                    {"start": [0.0, 0.0, 0.0]},
                    {"goal": [float("nan"), 1.0]},
                    {"model": "no-such-model"},
                    {"num_chunks": planning.max_num_chunks + 1},
                ]
            )
            kwargs = {"start": start, "goal": goal, "model": name, **bad}
            client.plan(kwargs.pop("start"), kwargs.pop("goal"), **kwargs)
        elif kind == "query":
            client.list_models() if rng.random() < 0.5 else client.get_model(name)
        elif (status := client.health()) != "SERVING":
            return kind, status, None
    except PlannerError as error:
        return kind, error.code.name, None
    return kind, "OK", latency


class Traffic:
    """``clients`` threads calling back to back until ``stop_at``; counts outcomes and plan latencies."""

    def __init__(self, target: str, models: dict, clients: int, seed: int, stop_at: float):
        self.counts: Counter = Counter()
        self.latencies: list[float] = []
        self._lock = threading.Lock()
        self._target, self._models, self._seed, self._stop_at = target, models, seed, stop_at
        self.threads = [threading.Thread(target=self._loop, args=(i,), daemon=True) for i in range(clients)]
        for thread in self.threads:
            thread.start()

    def _loop(self, index: int) -> None:
        rng = random.Random(self._seed * 1000 + index)
        with PlannerClient(self._target, timeout=120, retries=0) as client:
            while time.monotonic() < self._stop_at:
                kind, code, latency = one_call(client, rng, self._models)
                with self._lock:
                    self.counts[(kind, code)] += 1
                    if latency is not None:
                        self.latencies.append(latency)

    def running(self) -> bool:
        return any(thread.is_alive() for thread in self.threads)

    def join(self) -> None:
        for thread in self.threads:
            thread.join()


def reload_new_version(repository: Path, models: dict, target: str, at_s: float) -> dict:
    """Publish a new version of the first model and call ReloadModels: what an operator does mid-traffic."""
    name = sorted(models)[0]
    version = add_version(repository, name)
    with PlannerClient(target, retries=0) as admin:
        response = admin.reload_models()
    report = {"model": name, "version": version, "loaded": list(response.loaded), "failed": list(response.failed)}
    print(f"reload at {at_s:.0f} s: {report}", flush=True)
    return report


def summary(traffic: Traffic, samples: list[dict], elapsed: float, clients: int, models: dict, reload) -> dict:
    counts, latencies = traffic.counts, traffic.latencies
    unexpected = {f"{k}/{c}": n for (k, c), n in counts.items() if c not in EXPECTED[k]}

    def over_time(key: str, scale: float = 1.0) -> dict:
        return {
            "start": samples[0][key] / scale,
            "peak": max(s[key] for s in samples) / scale,
            "end": samples[-1][key] / scale,
        }

    return {
        "minutes": elapsed / 60,
        "clients": clients,
        "models": sorted(models),
        "calls": {f"{k}/{c}": n for (k, c), n in sorted(counts.items())},
        "plans_served": counts[("plan", "OK")],
        "plan_p50_s": float(np.median(latencies)) if latencies else None,
        "plan_p99_s": float(np.percentile(latencies, 99)) if latencies else None,
        "rss_mib": over_time("VmRSS", 1024),
        "threads": over_time("Threads"),
        "reload": reload,
        "unexpected": unexpected,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    scratch = Path(tempfile.mkdtemp(prefix="compdiffuser-soak-"))
    repository = scratch / "models"
    shutil.copytree(args.models, repository)
    models = {}  # name -> (its env's task problems, 1 first; its architecture; its planning defaults)
    for name, versions in find_model_dirs(repository).items():
        manifest = read_manifest(versions[-1])
        tasks = [task_problem(manifest.data, t) for t in range(1, task_count(manifest.data) + 1)]
        models[name] = (tasks, architecture(manifest.architecture), manifest.planning)
    server = ServerProcess(repository, "--reload-rpc", metrics_port=None).start()
    duration = args.minutes * 60
    began = time.monotonic()
    samples = [proc_status(server.pid)]
    traffic = Traffic(server.target, models, args.clients, args.seed, began + duration)
    reload_report = None
    try:
        while traffic.running():
            time.sleep(5.0)
            samples.append(proc_status(server.pid))
            if reload_report is None and time.monotonic() - began >= duration / 2:
                reload_report = reload_new_version(repository, models, server.target, time.monotonic() - began)
        traffic.join()
        samples.append(proc_status(server.pid))
    finally:
        server.stop()
        shutil.rmtree(scratch, ignore_errors=True)

    elapsed = time.monotonic() - began
    report = summary(traffic, samples, elapsed, args.clients, models, reload_report)
    print(json.dumps(report, indent=2))
    write_report(args.json, report)
    rss, unexpected = report["rss_mib"], report["unexpected"]
    print(
        f"soak {elapsed / 60:.1f} min, {args.clients} clients: {sum(traffic.counts.values())} calls, "
        f"{report['plans_served']} plans served, unexpected statuses {sum(unexpected.values())}, "
        f"RSS {rss['start']:.0f} -> {rss['end']:.0f} MiB (peak {rss['peak']:.0f})"
    )
    return 1 if unexpected or not reload_report or reload_report["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
